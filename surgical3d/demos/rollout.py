"""Running an episode: at each step the world is observed (and rendered), an actor (the scripted
expert, a trained policy, a replay) commands the arms, the world moves and the task's monitor
updates. The same loop records demonstrations and evaluates policies.

Recording (POLICY.md §4.6): T steps give T + 1 states; frame t holds the observation and state
at t and the action a_t from state t to t + 1, so every frame has a true next pose. Measured
poses carry the episode's kinematic offset B (identity unless the recipe sets one): in the
endoscope frame Ê = B · E, the paper's constant kinematic error.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..recipe import Recipe
from . import actions as act
from .control import rotation
from .episode import DEMO_STREAM, Episode, draw_episode
from .render import EpisodeRenderer
from .tasks import Expert, Monitor, get_task
from .world import World, se3_inv

#: An actor's view of a step: (world, measured tool poses in the endoscope frame (n, 4, 4),
#: measured jaws (n,), (left, right) RGB or None) -> joint commands per arm.
Actor = Callable[[World, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None], dict[str, np.ndarray]]


def kinematic_offset(recipe: Recipe, index: int) -> np.ndarray:
    """The episode's constant measurement error B (4, 4): a translation of
    ``kinematic_offset_mm`` and a rotation of ``kinematic_offset_deg`` about random axes (its
    own stream: the offset moves no other draw). Identity when both are 0."""
    demo = recipe.demo
    B = np.eye(4)
    if demo is None or (demo.kinematic_offset_mm == 0 and demo.kinematic_offset_deg == 0):
        return B
    rng = np.random.default_rng([recipe.render.seed, index, DEMO_STREAM + 1])
    d, axis = rng.normal(size=3), rng.normal(size=3)
    B[:3, 3] = d / np.linalg.norm(d) * demo.kinematic_offset_mm / 1000.0
    B[:3, :3] = rotation(axis / np.linalg.norm(axis) * math.radians(demo.kinematic_offset_deg))
    return B


@dataclass
class Trajectory:
    """What one episode recorded: per state s = 0..T the true tool poses ``tool_world``
    (T+1, n, 4, 4), joints (T+1, n, 7), measured poses in the endoscope frame ``ee_cam``
    (T+1, n, 4, 4), jaws (T+1, n), the first body's pose (T+1, 4, 4), the expert's phase index
    (T+1,), success so far (T+1,); per frame t < T the images (when rendered)."""

    tool_world: list[np.ndarray] = field(default_factory=list)
    joints: list[np.ndarray] = field(default_factory=list)
    ee_cam: list[np.ndarray] = field(default_factory=list)
    jaw: list[np.ndarray] = field(default_factory=list)
    body: list[np.ndarray] = field(default_factory=list)
    phase: list[int] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    left: list[np.ndarray] = field(default_factory=list)
    right: list[np.ndarray] = field(default_factory=list)
    subtasks: dict[str, bool] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.tool_world) - 1

    def actions(self) -> np.ndarray:
        """(T, 7·n) endoscope-centric relative actions from the measured poses (eq. 3)."""
        return act.encode_actions(np.eye(4), np.stack(self.ee_cam), np.stack(self.jaw))

    def states(self) -> np.ndarray:
        """(T+1, 10·n) robot states from the measured poses."""
        return np.stack([act.encode_state(e, j) for e, j in zip(self.ee_cam, self.jaw, strict=True)])


@dataclass
class EpisodeResult:
    episode: Episode
    trajectory: Trajectory
    success: bool
    steps: int
    phases: tuple[str, ...]
    monitor: Monitor


def run_episode(
    recipe: Recipe,
    index: int,
    renderer: EpisodeRenderer | Callable[[Episode], EpisodeRenderer] | None = None,
    actor: Callable[[Episode], Actor] | None = None,
    max_steps: int | None = None,
    stop_on_success: bool = True,
    on_render: Callable[[int, dict[str, Any], tuple[np.ndarray, np.ndarray]], None] | None = None,
) -> EpisodeResult:
    """Run episode ``index`` of ``recipe``: ``actor(episode)`` makes the step function (default:
    the task's scripted expert); ``renderer(episode)`` the per-step renderer (None: no images).
    Ends at success (when ``stop_on_success``) or after ``max_steps`` (default the recipe's).
    ``on_render(t, eyes, rgb)`` sees each frame's renders (exact depth and ids) and final RGB."""
    assert recipe.demo is not None
    demo = recipe.demo
    task = get_task(demo.task)
    episode = draw_episode(recipe, index, task)
    world = episode.world
    monitor = task.monitor(episode, demo)
    expert: Expert | None = None
    if actor is None:
        expert = task.expert(episode, demo)
        step_fn: Actor = lambda w, ee, jaw, rgb: expert.act(w)  # noqa: E731
    else:
        step_fn = actor(episode)
    C_inv = se3_inv(episode.sample.cam2world_left)
    B = kinematic_offset(recipe, index)
    rend = renderer(episode) if callable(renderer) and not isinstance(renderer, EpisodeRenderer) else renderer
    traj = Trajectory()
    first_body = next(iter(world.bodies.values()), None)

    def record() -> tuple[np.ndarray, np.ndarray]:
        ee_w = np.stack([a.ee() for a in world.arms])
        ee_c = np.einsum("ij,njk->nik", B @ C_inv, ee_w)
        jaw = np.array([a.q[6] for a in world.arms])
        traj.tool_world.append(ee_w)
        traj.joints.append(np.stack([a.q.copy() for a in world.arms]))
        traj.ee_cam.append(ee_c)
        traj.jaw.append(jaw)
        traj.body.append(first_body.pose.copy() if first_body is not None else np.eye(4))
        phase = expert.phase if expert is not None else ""
        traj.phase.append(task.phases.index(phase) if phase in task.phases else -1)
        traj.success.append(monitor.success)
        return ee_c, jaw

    limit = max_steps or demo.max_steps
    try:
        ee_c, jaw = record()
        for t in range(limit):
            rgb = None
            if rend is not None:
                eyes = rend.render()
                rgb = rend.rgb(eyes, t)
                if on_render is not None:
                    on_render(t, eyes, rgb)
                traj.left.append(rgb[0])
                traj.right.append(rgb[1])
            world.step(step_fn(world, ee_c, jaw, rgb))
            monitor.update(world)
            ee_c, jaw = record()
            if monitor.success and stop_on_success:
                break
    finally:
        if rend is not None and rend is not renderer:
            rend.close()
    traj.subtasks = dict(monitor.subtasks)
    return EpisodeResult(episode, traj, monitor.success, traj.steps, task.phases, monitor)


def episode_params(result: EpisodeResult) -> dict[str, Any]:
    """The JSON-ready record of an episode for the manifest."""
    ep = result.episode
    return {
        "index": ep.index,
        "sample_id": ep.sample.sample_id,
        "success": bool(result.success),
        "length": result.steps,
        "subtasks": {k: bool(v) for k, v in result.monitor.subtasks.items()},
        **ep.params,
    }
