"""Task-space motion for the scripted experts: rate-limited steps towards a target jaw pose,
turned into joint commands by the arm's inverse kinematics (SurRoL-style proportional moves,
with the limits of POLICY.md §4.5)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import kinematics as kin

REACHED_M = 2e-4  # a waypoint is reached within 0.2 mm ...
REACHED_RAD = math.radians(1.0)  # ... 1 degree of rotation ...
REACHED_JAW_RAD = math.radians(1.0)  # ... and 1 degree of jaw


def rotvec(R: np.ndarray) -> np.ndarray:
    """The rotation vector (axis × angle, (3,)) of rotation matrix ``R`` (angle in [0, π])."""
    c = (np.trace(R) - 1.0) / 2.0
    angle = math.acos(min(1.0, max(-1.0, c)))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-7:
        return w / 2.0
    if math.pi - angle < 1e-4:  # near π: the axis from the symmetric part
        M = (R + np.eye(3)) / 2.0
        axis = M[int(np.argmax(np.diag(M)))]
        axis = axis / np.linalg.norm(axis)
        if np.dot(axis, w) < 0:
            axis = -axis
        return axis * angle
    return w * (angle / (2.0 * math.sin(angle)))


def rotation(rv: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation matrix of rotation vector ``rv`` (3,)."""
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.eye(3)
    k = rv / angle
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


@dataclass(frozen=True)
class Speeds:
    """The expert's per-step limits at ``fps``: tip speed, wrist angular speed, jaw speed."""

    m_s: float
    rad_s: float
    jaw_rad_s: float
    fps: int

    @property
    def dt(self) -> float:
        return 1.0 / self.fps


def pose_error(T: np.ndarray, T_target: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) between two poses."""
    return float(np.linalg.norm(T_target[:3, 3] - T[:3, 3])), float(
        np.linalg.norm(rotvec(T[:3, :3].T @ T_target[:3, :3]))
    )


def reached(T: np.ndarray, jaw: float, T_target: np.ndarray, jaw_target: float) -> bool:
    """Whether a waypoint (pose and jaw) is reached within the tolerances above."""
    dp, da = pose_error(T, T_target)
    return dp < REACHED_M and da < REACHED_RAD and abs(jaw - jaw_target) < REACHED_JAW_RAD


def step_towards(
    T: np.ndarray, jaw: float, T_target: np.ndarray, jaw_target: float, speeds: Speeds
) -> tuple[np.ndarray, float]:
    """One rate-limited step from (T, jaw) towards the target: straight-line translation of at
    most ``m_s·dt``, rotation along the geodesic by at most ``rad_s·dt``, jaw by at most
    ``jaw_rad_s·dt``."""
    dt = speeds.dt
    dp = T_target[:3, 3] - T[:3, 3]
    n = float(np.linalg.norm(dp))
    step_p = dp if n <= speeds.m_s * dt else dp * (speeds.m_s * dt / n)
    rv = rotvec(T[:3, :3].T @ T_target[:3, :3])
    a = float(np.linalg.norm(rv))
    if a > speeds.rad_s * dt:
        rv = rv * (speeds.rad_s * dt / a)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ rotation(rv)
    out[:3, 3] = T[:3, 3] + step_p
    dj = float(np.clip(jaw_target - jaw, -speeds.jaw_rad_s * dt, speeds.jaw_rad_s * dt))
    return out, jaw + dj


def command(arm: kin.ArmGeometry, q: np.ndarray, T_target: np.ndarray, jaw_target: float) -> np.ndarray:
    """Joint command reaching ``T_target`` (^W T_E) as closely as the arm allows, warm-started
    at ``q``; the jaw clamped to the tool's range."""
    res = kin.ik(arm, T_target, q)
    q_new = np.array(res.q, dtype=np.float64)
    q_new[6] = jaw_target
    return kin.clamp(arm, q_new)
