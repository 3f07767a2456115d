"""Compose one randomised sample as a USD stage: template + assets + stereo rig + light.

``draw_sample(recipe, index)`` draws every random value from ``default_rng([seed, index])``
(and only from it); ``build_stage(sample, texture_dir)`` turns the draw into a usd-core stage
that usdview / Omniverse open as is and that :mod:`surgical3d.render` renders.
"""

from __future__ import annotations

from .coverage import inside_tissue, view_fractions, world_triangles, zbuffer
from .sampling import MAX_POSE_TRIES, draw_asset, draw_effects, draw_light, draw_rig, draw_sample
from .scene import (
    INSTANCE_ID_KEY,
    MAX_INSTANCES_PER_CLASS,
    SCENES_DIR,
    Instance,
    Sample,
    instance_id,
    instance_table,
    sample_id,
    sample_rng,
    template_path,
)
from .usd import _blackbody_rgb, _gf_matrix, build_stage, compose_to_file, stage_cameras, validate_stage

__all__ = [
    "INSTANCE_ID_KEY",
    "MAX_INSTANCES_PER_CLASS",
    "MAX_POSE_TRIES",
    "SCENES_DIR",
    "Instance",
    "Sample",
    "_blackbody_rgb",
    "_gf_matrix",
    "build_stage",
    "compose_to_file",
    "draw_asset",
    "draw_effects",
    "draw_light",
    "draw_rig",
    "draw_sample",
    "inside_tissue",
    "instance_id",
    "instance_table",
    "sample_id",
    "sample_rng",
    "stage_cameras",
    "template_path",
    "validate_stage",
    "view_fractions",
    "world_triangles",
    "zbuffer",
]
