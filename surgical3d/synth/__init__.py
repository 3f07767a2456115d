"""The synthetic stage: recipe → sample → USD stage → raster → effects → rows → shards.

In flow order:

- :mod:`.templates`, :mod:`.records`, :mod:`.coverage`, :mod:`.sampling` — ``draw_sample(recipe,
  index)`` draws every random value from ``default_rng([seed, index])`` (and only from it)
- :mod:`.usd_write` / :mod:`.usd_read` — the drawn sample as a usd-core stage (usdview and
  Omniverse open it as is), and the stage read back for drawing
- :mod:`.raster`, :mod:`.render` — our OpenGL rasteriser (EGL or OSMesa): RGB, exact z-depth, ids
- :mod:`.effects` — endoscope artefacts on RGB only
- :mod:`.plan`, :mod:`.worker`, :mod:`.executors`, :mod:`.pipeline` — shards of a dataset,
  rendered by workers in a local pool or on Ray, finalised through :mod:`surgical3d.dataset`
- :mod:`.checks` — the recipe checks that need generators, templates and files
"""

from .checks import check_recipe, load_recipe, loads_recipe
from .coverage import inside_tissue, view_fractions, world_triangles, zbuffer
from .effects import apply_effects
from .executors import EXECUTORS
from .pipeline import finalize, finalize_dir, finalize_if_complete, recipe_of, render_dataset
from .plan import ShardPlan, plan_shards, split_counts
from .records import (
    MAX_INSTANCES_PER_CLASS,
    Instance,
    Sample,
    instance_id,
    instance_table,
    sample_id,
    sample_rng,
)
from .render import EyeRender, RendererError, StageRenderer, select_backend
from .sampling import (
    MAX_POSE_TRIES,
    draw_asset,
    draw_contact,
    draw_effects,
    draw_fluid,
    draw_light,
    draw_rig,
    draw_sample,
)
from .templates import SCENES_DIR, known_templates, template_path
from .usd_common import INSTANCE_ID_KEY, blackbody_rgb
from .usd_read import stage_cameras, stage_to_scene
from .usd_write import build_stage, compose_to_file, validate_stage
from .worker import RenderWorker, WorkerSpec, render_sample, synthetic_row

__all__ = [
    "EXECUTORS",
    "INSTANCE_ID_KEY",
    "MAX_INSTANCES_PER_CLASS",
    "MAX_POSE_TRIES",
    "SCENES_DIR",
    "EyeRender",
    "Instance",
    "RenderWorker",
    "RendererError",
    "Sample",
    "ShardPlan",
    "StageRenderer",
    "WorkerSpec",
    "apply_effects",
    "blackbody_rgb",
    "build_stage",
    "check_recipe",
    "compose_to_file",
    "draw_asset",
    "draw_contact",
    "draw_effects",
    "draw_fluid",
    "draw_light",
    "draw_rig",
    "draw_sample",
    "finalize",
    "finalize_dir",
    "finalize_if_complete",
    "inside_tissue",
    "instance_id",
    "instance_table",
    "known_templates",
    "load_recipe",
    "loads_recipe",
    "plan_shards",
    "recipe_of",
    "render_dataset",
    "render_sample",
    "sample_id",
    "sample_rng",
    "select_backend",
    "split_counts",
    "stage_cameras",
    "stage_to_scene",
    "synthetic_row",
    "template_path",
    "validate_stage",
    "view_fractions",
    "world_triangles",
    "zbuffer",
]
