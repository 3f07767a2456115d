"""The kinematic world of one demonstration episode: arms about their trocars, rigid task bodies
that a closed jaw picks up, and one stereo render per step in which only the moving meshes are
uploaded again.

Grasping is kinematic attachment (SurRoL, LapGym): a body is taken when the jaw closes below
:data:`GRASP_CLOSED_DEG` with the body's grasp curve within ``grasp_tolerance_m`` of the jaws'
grip point, and let go when the jaw opens past :data:`RELEASE_OPEN_DEG`. No contact physics.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import kinematics as kin

GRASP_CLOSED_DEG = 5.0  # a jaw closed below this holds what lies at its grip point
RELEASE_OPEN_DEG = 15.0  # and lets go when it opens past this


def se3_inv(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid (4, 4) transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


@dataclass
class Arm:
    """One instrument on its arm: ``geom`` (trocar, limits), joints ``q`` (7,), and what the
    renderer needs to rebuild its meshes (the instance id and the shaft's albedo/roughness)."""

    name: str  # psm1, psm2
    geom: kin.ArmGeometry
    q: np.ndarray
    instance_id: int
    albedo: tuple[float, float, float]
    roughness: float
    holding: str | None = None  # name of the attached body

    @property
    def jaw_deg(self) -> float:
        return math.degrees(float(self.q[6]))

    def ee(self) -> np.ndarray:
        """^W T_E (4, 4)."""
        return kin.fk(self.geom, self.q)

    def grip_point(self) -> np.ndarray:
        """The jaws' grip point in the world (3,)."""
        T = self.ee()
        return T[:3, :3] @ kin.grasp_point_E(self.geom) + T[:3, 3]


@dataclass
class Body:
    """A rigid task object (or one mesh of it): world ``pose`` (4, 4), its ``rest`` pose, and
    ``grasp_distance(p_world) -> metres`` from a world point to the curve a jaw may take it by."""

    name: str
    instance_id: int
    mesh_index: int  # which of the instance's meshes (parts) this body moves
    pose: np.ndarray
    grasp_distance: Callable[[np.ndarray, np.ndarray], float]  # (pose, point) -> metres
    rest: np.ndarray = field(default_factory=lambda: np.eye(4))
    attached_to: str | None = None
    grip: np.ndarray | None = None  # ^E T_body while attached
    #: A deformable body (a thread, retracted tissue): ``deform(body) -> (vertices (N, 3),
    #: normals (N, 3), faces (F, 3))`` of its mesh now in its object frame, with the topology of
    #: the stage's mesh (same faces, so the uv carry over). None: rigid.
    deform: Callable[[Body], tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None


class World:
    """Arms and bodies of one episode; :meth:`step` moves the arms to commanded joint targets
    (clamped to the limits: the achieved pose is what gets recorded) and updates grasps."""

    def __init__(self, arms: list[Arm], bodies: list[Body], grasp_tolerance_m: float):
        self.arms = arms
        self.bodies = {b.name: b for b in bodies}
        self.grasp_tolerance_m = grasp_tolerance_m
        self.t = 0

    def arm(self, name: str) -> Arm:
        return next(a for a in self.arms if a.name == name)

    def step(self, q_targets: dict[str, np.ndarray]) -> None:
        """Set each named arm's joints (clamped), then attach / release / carry bodies."""
        for arm in self.arms:
            if arm.name in q_targets:
                arm.q = kin.clamp(arm.geom, np.asarray(q_targets[arm.name], np.float64))
        for arm in self.arms:
            T_E = arm.ee()
            if arm.holding is not None:
                body = self.bodies[arm.holding]
                if arm.jaw_deg > RELEASE_OPEN_DEG:
                    body.attached_to, body.grip, arm.holding = None, None, None
                else:
                    assert body.grip is not None
                    body.pose = T_E @ body.grip
                continue
            if arm.jaw_deg >= GRASP_CLOSED_DEG:
                continue
            p = arm.grip_point()
            for body in self.bodies.values():
                if body.attached_to is None and body.grasp_distance(body.pose, p) <= self.grasp_tolerance_m:
                    body.attached_to, arm.holding = arm.name, body.name
                    body.grip = se3_inv(T_E) @ body.pose
                    break
        self.t += 1

    def snapshot(self) -> dict[str, Any]:
        """Poses, joints and grasps now (copies), for recording."""
        return {
            "q": {a.name: a.q.copy() for a in self.arms},
            "ee": {a.name: a.ee() for a in self.arms},
            "bodies": {n: b.pose.copy() for n, b in self.bodies.items()},
            "holding": {a.name: a.holding for a in self.arms},
        }
