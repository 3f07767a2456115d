"""Drawing one episode: the scene of sample ``index`` (every domain-randomised draw of
:func:`surgical3d.synth.sampling.draw_sample`: rig, camera pose, assets, light, effects), then,
from a stream of its own, the task's region, object placement, trocars and expert speeds."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import stereo_rig
from ..errors import RecipeError
from ..recipe import DemoConfig, Recipe
from ..synth import coverage
from ..synth.records import Instance, Sample
from ..synth.sampling import draw_sample
from . import kinematics as kin
from .control import Speeds
from .world import Arm, World

#: The episode's own draws come from default_rng([seed, index, DEMO_STREAM]), so adding them
#: moves no draw of the sample (the same index renders the same scene as ``surgical3d render``).
DEMO_STREAM = 16
MAX_REGION_TRIES = 200
ARM_NAMES = ("psm1", "psm2")
MAX_DEPTH_OVER_WD = 1.5


@dataclass
class Episode:
    """Everything drawn for episode ``index``: the scene ``sample``, the kinematic ``world``,
    the region of the task object, the expert's ``speeds`` and per-task values in ``params``
    (JSON-ready, stored in the manifest), and the generator for execution noise."""

    index: int
    sample: Sample
    world: World
    region: str
    speeds: Speeds
    params: dict[str, Any]
    rng: np.random.Generator
    task_state: dict[str, Any] = field(default_factory=dict)


def episode_rng(recipe: Recipe, index: int) -> np.random.Generator:
    """The generator of episode ``index``'s own draws (after the sample's)."""
    return np.random.default_rng([recipe.render.seed, index, DEMO_STREAM])


def draw_region(demo: DemoConfig, rng: np.random.Generator) -> str:
    """A region name drawn with the recipe's weights (sorted names: the draw is stable)."""
    names = sorted(demo.regions)
    w = np.array([demo.regions[n] for n in names], np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def tissue_depth(sample: Sample) -> tuple[np.ndarray, np.ndarray]:
    """The coarse z-buffer of the sample's tissue from the left eye: (depth (gh, gw), K of the grid)."""
    tissue = [i for i in sample.instances if i.is_tissue]
    Kg, gw, gh = coverage.grid_K(sample.K_left, sample.width, sample.height)
    return coverage.zbuffer(coverage.world_triangles(tissue), sample.cam2world_left, Kg, gw, gh), Kg


def point_in_region(
    sample: Sample, demo: DemoConfig, region: str, rng: np.random.Generator, depth: np.ndarray, Kg: np.ndarray
) -> np.ndarray:
    """A world point on the tissue seen at a pixel of ``region`` (its radius about the principal
    point, in half image heights), no deeper than :data:`MAX_DEPTH_OVER_WD` working distances
    (a grazing view sees far-off floor the arms cannot reach). Raises RecipeError when the
    region shows no such tissue."""
    gh, gw = depth.shape
    half = gh / 2.0
    max_depth = MAX_DEPTH_OVER_WD * float(sample.params["camera"]["working_distance_m"])
    lo, hi = (0.0, demo.inner_radius) if region == "inner" else (demo.inner_radius, demo.outer_radius)
    cx, cy = Kg[0, 2], Kg[1, 2]
    for _ in range(MAX_REGION_TRIES):
        r = math.sqrt(rng.uniform(lo * lo, hi * hi)) * half  # uniform over the annulus
        phi = rng.uniform(0, 2 * math.pi)
        u, v = cx + r * math.cos(phi), cy + r * math.sin(phi)
        iu, iv = round(u), round(v)
        if not (1 <= iu < gw - 1 and 1 <= iv < gh - 1):
            continue
        d = depth[iv, iu]
        if d <= 0 or d > max_depth:
            continue
        return stereo_rig.transform(sample.cam2world_left, np.linalg.inv(Kg) @ np.array([u, v, 1.0]) * d)
    raise RecipeError("demo.regions", region, f"no tissue seen in region {region!r} of sample {sample.index}")


def yaw_pose(theta: float, t: np.ndarray) -> np.ndarray:
    """object2world turning by ``theta`` about world z, at ``t``."""
    T = np.eye(4)
    c, s = math.cos(theta), math.sin(theta)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = t
    return T


def tool_instances(sample: Sample) -> list[tuple[Instance, dict[str, Any]]]:
    """The sample's placed instruments with their records (composer order)."""
    recs = {r.get("id"): r for r in sample.params.get("instances", [])}
    return [
        (inst, recs[inst.instance_id])
        for inst in sample.instances
        if "tool_index" in inst.parts[0].meta and "tip_m" in recs.get(inst.instance_id, {})
    ]


def make_arms(sample: Sample, demo: DemoConfig, rng: np.random.Generator, n_arms: int) -> list[Arm]:
    """The first ``n_arms`` instruments of the sample on arms whose trocars lie
    ``demo.rcm_distance_m`` up their shafts, starting at the composer's pose and articulation."""
    from ..assets.instruments import TOOLS

    tools = tool_instances(sample)
    if len(tools) < n_arms:
        raise RecipeError(
            "scene.assets",
            len(tools),
            f"the task needs {n_arms} instrument(s) placed near the target, got {len(tools)}",
        )
    arms = []
    for name, (inst, rec) in zip(ARM_NAMES, tools[:n_arms], strict=False):
        meta = inst.parts[0].meta
        tool = list(TOOLS)[int(meta["tool_index"])]
        geom, q0 = kin.arm_through(tool, float(rec["scale"]), inst.object2world, demo.rcm_distance_m.sample(rng))
        q = np.array(q0, dtype=np.float64)
        q[4] = math.radians(meta["wrist_pitch_deg"])
        q[5] = math.radians(meta["wrist_yaw_deg"])
        q[6] = math.radians(meta["jaw_deg"])
        shaft = inst.parts[0]
        albedo = (float(shaft.albedo[0]), float(shaft.albedo[1]), float(shaft.albedo[2]))
        arms.append(Arm(name, geom, kin.clamp(geom, q), inst.instance_id, albedo, float(shaft.roughness)))
    return arms


def draw_speeds(demo: DemoConfig, rng: np.random.Generator) -> Speeds:
    return Speeds(
        demo.speed_m_s.sample(rng),
        math.radians(demo.angular_speed_deg_s.sample(rng)),
        math.radians(demo.jaw_speed_deg_s.sample(rng)),
        demo.fps,
    )


def draw_episode(recipe: Recipe, index: int, task) -> Episode:
    """Episode ``index`` of ``recipe`` (which must have a ``[demo]`` section) for ``task`` (a
    :class:`surgical3d.demos.tasks.Task`: its ``n_arms`` and ``setup``)."""
    if recipe.demo is None:
        raise RecipeError("demo", None, "the recipe has no [demo] section", recipe.path or None)
    demo = recipe.demo
    sample = draw_sample(recipe, index, look_at=demo.look_at)
    rng = episode_rng(recipe, index)
    region = draw_region(demo, rng)
    speeds = draw_speeds(demo, rng)
    arms = make_arms(sample, demo, rng, task.n_arms)
    world, params = task.setup(sample, demo, region, arms, rng)
    params = {"region": region, "speeds": speeds.__dict__, **params}
    return Episode(index, sample, world, region, speeds, params, rng)
