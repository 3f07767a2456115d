"""The ``peg_pickup`` task (the paper's peg pick-up): grasp the ring of a ring-on-post peg and
hold it ``success_lift_m`` above its rest height for ``hold_s``."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..errors import RecipeError
from ..recipe import DemoConfig
from . import kinematics as kin
from .control import Speeds, command, reached, step_towards
from .episode import Episode, point_in_region, tissue_depth, yaw_pose
from .registry import Task, register_task
from .world import Arm, Body, World, se3_inv


def _ring_geometry(part) -> tuple[float, float]:
    """(centreline radius, centreline height) of a peg's ring part in its object frame: the
    tube is sampled evenly round, so the means of the vertices' radius and height are exact."""
    v = part.vertices
    return float(np.mean(np.hypot(v[:, 0], v[:, 1]))), float(np.mean(v[:, 2]))


def _ring_distance(R: float, zc: float) -> Callable[[np.ndarray, np.ndarray], float]:
    def dist(pose: np.ndarray, p: np.ndarray) -> float:
        q = se3_inv(pose)[:3, :3] @ p + se3_inv(pose)[:3, 3]
        return float(math.hypot(math.hypot(q[0], q[1]) - R, q[2] - zc))

    return dist


def _peg_setup(sample, demo, region, arms, rng):
    pegs = [i for i in sample.instances if i.parts and i.parts[0].name == "ring"]
    if not pegs:
        raise RecipeError("scene.assets", None, 'peg_pickup needs a peg asset (kind = "peg")')
    peg = pegs[0]
    depth, Kg = tissue_depth(sample)
    p = point_in_region(sample, demo, region, rng, depth, Kg)
    peg.object2world = yaw_pose(rng.uniform(0, 2 * math.pi), p - np.array([0.0, 0.0, 0.0005]))
    R, zc = _ring_geometry(peg.parts[0])
    ring = Body("ring", peg.instance_id, 0, peg.object2world.copy(), _ring_distance(R, zc), peg.object2world.copy())
    world = World(arms, [ring], demo.grasp_tolerance_m)
    params = {
        "object_m": p.tolist(),
        "ring_radius_m": R,
        "ring_height_m": zc,
        "approach_height_m": demo.approach_height_m.sample(rng),
        "lift_m": demo.lift_m.sample(rng),
    }
    return world, params


def grasp_pose_on_ring(world: World, arm: Arm, R: float, zc: float) -> np.ndarray:
    """^W T_E that puts the grip point on the ring's centreline at the point facing the arm's
    trocar, the jaws across the tube (E's x along the tube) and the wrist nearly straight."""
    ring = world.bodies["ring"]
    T = ring.pose
    rcm_local = se3_inv(T)[:3, :3] @ arm.geom.rcm + se3_inv(T)[:3, 3]
    a = math.atan2(rcm_local[1], rcm_local[0])
    p = T[:3, :3] @ np.array([R * math.cos(a), R * math.sin(a), zc]) + T[:3, 3]
    x = T[:3, :3] @ np.array([-math.sin(a), math.cos(a), 0.0])
    s = arm.geom.rcm - p
    z = s - np.dot(s, x) * x
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, z], axis=1)
    out[:3, 3] = p - out[:3, :3] @ kin.grasp_point_E(arm.geom)
    return out


class PegExpert:
    """approach (above the grasp point, jaw open) → descend → close → lift → hold; a close that
    took nothing reopens and approaches again."""

    def __init__(self, episode: Episode, demo: DemoConfig):
        self.episode, self.demo = episode, demo
        self.speeds: Speeds = episode.speeds
        self.arm = episode.world.arms[0]
        self.R, self.zc = episode.params["ring_radius_m"], episode.params["ring_height_m"]
        self.height, self.lift = episode.params["approach_height_m"], episode.params["lift_m"]
        self.open = math.radians(min(45.0, 0.8 * math.degrees(self.arm.geom.max_jaw_rad)))
        self.phase = "approach"
        self.lift_target: np.ndarray | None = None
        self.retries = 0

    def _target(self, world: World) -> tuple[np.ndarray, float]:
        if self.phase in ("lift", "hold"):
            assert self.lift_target is not None
            return self.lift_target, 0.0
        grasp = grasp_pose_on_ring(world, self.arm, self.R, self.zc)
        if self.phase == "approach":
            above = grasp.copy()
            above[2, 3] += self.height
            return above, self.open
        return grasp, (self.open if self.phase == "descend" else 0.0)

    def act(self, world: World) -> dict[str, np.ndarray]:
        arm = self.arm
        T, jaw = arm.ee(), float(arm.q[6])
        target, jaw_t = self._target(world)
        if reached(T, jaw, target, jaw_t):
            if self.phase == "approach":
                self.phase = "descend"
            elif self.phase == "descend":
                self.phase = "close"
            elif self.phase == "close":
                if arm.holding == "ring":
                    self.phase = "lift"
                    self.lift_target = T.copy()
                    self.lift_target[2, 3] += self.lift
                else:
                    self.phase, self.retries = "approach", self.retries + 1
            elif self.phase == "lift":
                self.phase = "hold"
            target, jaw_t = self._target(world)
        T_cmd, jaw_cmd = step_towards(T, jaw, target, jaw_t, self.speeds)
        if self.demo.execution_noise_m > 0 and self.phase != "hold":
            T_cmd[:3, 3] += self.episode.rng.normal(0.0, self.demo.execution_noise_m, 3)
        return {arm.name: command(arm.geom, arm.q, T_cmd, jaw_cmd)}


class PegMonitor:
    """Success: the ring held by a jaw ≥ ``success_lift_m`` above its rest height for
    ``hold_s`` without a break."""

    def __init__(self, episode: Episode, demo: DemoConfig):
        self.rest_z = float(episode.world.bodies["ring"].rest[2, 3])
        self.need = max(1, round(demo.hold_s * demo.fps))
        self.lift = demo.success_lift_m
        self.count = 0
        self.success = False
        self.subtasks = {"grasp": False, "lift": False}

    def update(self, world: World) -> None:
        ring = world.bodies["ring"]
        held = ring.attached_to is not None
        up = held and float(ring.pose[2, 3]) - self.rest_z >= self.lift
        self.subtasks["grasp"] |= held
        self.subtasks["lift"] |= up
        self.count = self.count + 1 if up else 0
        self.success |= self.count >= self.need


register_task(
    Task(
        "peg_pickup",
        "pick up the peg and hold it above the phantom",
        1,
        _peg_setup,
        PegExpert,
        PegMonitor,
        ("approach", "descend", "close", "lift", "hold"),
    )
)
