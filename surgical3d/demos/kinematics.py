"""Kinematics of a da Vinci PSM-like arm about a remote centre of motion (POLICY.md §4.1–4.2).

Seven joints ``q = (pan, tilt, insertion, roll, wrist_pitch, wrist_yaw, jaw)`` (radians, the
insertion in metres). The shaft pivots about the trocar point ``rcm`` (pan, tilt), slides through
it (insertion: the distance from the RCM to the tip) and turns about itself (roll); the EndoWrist
pitches and yaws the jaws exactly as :func:`surgical3d.assets.instruments.build_tool` bends its
mesh, so a pose from :func:`fk_tool` is the ``object2world`` the composer gives the tool's parts.

Frames: ``^W T_O`` is the instrument's ``object2world`` (origin at the tip with the jaws closed
and the wrist straight, +z along the shaft toward the trocar); ``^W T_E`` is the end-effector
(jaw) frame after the wrist's articulation, ``^W T_E = ^W T_O · ^O T_E(pitch, yaw)`` with

    ^O T_E(p, y) = T(p_p)·R_y(p)·T(−p_p)·T(p_y)·R_x(y)·T(−p_y),
    p_y = (0, 0, L_jaw·s), p_p = (0, 0, (L_jaw + L_wrist)·s),

``R_x``, ``R_y`` being the right-handed rotations :func:`surgical3d.assets.geometry.rotate`
applies (about y: z -> x). Everything is float64; poses are 4x4 homogeneous matrices.

Inverse kinematics is closed-form (the RCM fixes the shaft line through the trocar and the wrist's
pitch pivot, which the target's yaw axis places), refined by damped least squares within the joint
limits. A target outside the limits is not reached: the returned ``q`` is clipped to the limits
and callers record the pose ``fk(arm, q)`` it achieves, so every recorded action is realisable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..assets.instruments import SHAFT_LENGTH_M, TOOLS

JOINTS = ("pan", "tilt", "insertion", "roll", "wrist_pitch", "wrist_yaw", "jaw")

#: One radian of rotation error weighs as much as this many metres of position error in the
#: least-squares refinement (what "closest" means for a target outside the limits).
POS_WEIGHT_M = 0.01

#: Extra length of the shaft above the pitch pivot beyond ``wrist_m``: build_tool starts the
#: shaft 3 mm above the pitch axis (its ``shaft_z0``).
_SHAFT_START_M = 0.003


def rot_x(angle: float) -> np.ndarray:
    """(3, 3) right-handed rotation by ``angle`` rad about x (y -> z), as ``rotate(v, 0, ...)``."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """(3, 3) right-handed rotation by ``angle`` rad about y (z -> x), as ``rotate(v, 1, ...)``."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """(3, 3) right-handed rotation by ``angle`` rad about z (x -> y)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class ArmGeometry:
    """One PSM-like arm holding instrument ``tool`` (a :data:`TOOLS` key) at ``scale``.

    ``rcm``: (3,) world trocar point (m). ``R_rcm``: (3, 3) the arm's base frame at the trocar;
    its +z is the shaft direction (tip toward trocar) at pan = tilt = 0. ``insertion_range_m``:
    (low, high) distance from the RCM to the tip; the low end must keep the wrist's pitch pivot
    inside the body (past the RCM), the high end must leave the RCM on the shaft.
    ``wrist_limit_rad`` bounds |pitch| and |yaw|, ``pan_tilt_limit_rad`` bounds |pan| and |tilt|,
    ``roll_limit_rad`` bounds |roll|; the jaw opening (full angle) is in [0, ``max_jaw_rad``]
    (NaN: the tool's ``max_jaw_deg``). Raises ValueError on a value that breaks these rules.
    """

    tool: str
    scale: float
    rcm: np.ndarray
    R_rcm: np.ndarray
    insertion_range_m: tuple[float, float] = (0.03, 0.25)
    wrist_limit_rad: float = math.radians(80.0)
    pan_tilt_limit_rad: float = math.radians(75.0)
    roll_limit_rad: float = math.pi
    max_jaw_rad: float = math.nan

    def __post_init__(self) -> None:
        if self.tool not in TOOLS:
            raise ValueError(f"unknown tool {self.tool!r}: known tools are {', '.join(TOOLS)}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale = {self.scale!r}: must be a positive number")
        rcm = np.array(self.rcm, dtype=np.float64)
        if rcm.shape != (3,) or not np.all(np.isfinite(rcm)):
            raise ValueError(f"rcm must be a finite (3,) point, got shape {rcm.shape}")
        R = np.array(self.R_rcm, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"R_rcm must have shape (3, 3), got {R.shape}")
        if not (np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0):
            raise ValueError("R_rcm must be a rotation (orthonormal, determinant +1)")
        rcm.flags.writeable = False
        R.flags.writeable = False
        object.__setattr__(self, "rcm", rcm)
        object.__setattr__(self, "R_rcm", R)
        spec = TOOLS[self.tool]
        lo, hi = (float(x) for x in self.insertion_range_m)
        pivot = (spec.jaw_length + spec.wrist_m) * self.scale
        length = (spec.jaw_length + spec.wrist_m + _SHAFT_START_M + SHAFT_LENGTH_M) * self.scale
        if not lo > pivot:
            raise ValueError(
                f"insertion_range_m = {self.insertion_range_m!r}: the low end must exceed the wrist's "
                f"pitch pivot height {pivot:.6g} m (the wrist must be past the RCM)"
            )
        if not lo < hi <= length:
            raise ValueError(
                f"insertion_range_m = {self.insertion_range_m!r}: must be low < high <= {length:.6g} m (the tool's length)"
            )
        object.__setattr__(self, "insertion_range_m", (lo, hi))
        for name, bound in (
            ("wrist_limit_rad", math.pi / 2),
            ("pan_tilt_limit_rad", math.pi / 2),
            ("roll_limit_rad", math.inf),
        ):
            value = getattr(self, name)
            if not 0 < value < bound:
                raise ValueError(f"{name} = {value!r}: must be in (0, {bound:.6g})")
        tool_jaw = math.radians(spec.max_jaw_deg)
        jaw = tool_jaw if math.isnan(self.max_jaw_rad) else float(self.max_jaw_rad)
        if not 0 <= jaw <= tool_jaw:
            raise ValueError(f"max_jaw_rad = {self.max_jaw_rad!r}: must be in [0, {tool_jaw:.6g}] for {self.tool}")
        object.__setattr__(self, "max_jaw_rad", jaw)


@dataclass(frozen=True)
class IKResult:
    """What :func:`ik` found: ``q`` (7,) within the limits, whether it reaches the target
    (``converged``: both errors within ``tol``), the remaining position error (m) and rotation
    error (rad) of ``fk(arm, q)`` against the target, and the refinement iterations used."""

    q: np.ndarray
    converged: bool
    pos_err_m: float
    rot_err_rad: float
    iterations: int


def _check_q(q) -> np.ndarray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (7,):
        raise ValueError(f"q must have shape (7,) ({', '.join(JOINTS)}), got {arr.shape}")
    return arr


def _check_pose(T, name: str) -> np.ndarray:
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {arr.shape}")
    return arr


def _pivots(arm: ArmGeometry) -> tuple[float, float]:
    """Heights (m) of the yaw axis and the pitch pivot above the tip in O."""
    spec = TOOLS[arm.tool]
    return spec.jaw_length * arm.scale, (spec.jaw_length + spec.wrist_m) * arm.scale


def joint_limits(arm: ArmGeometry) -> np.ndarray:
    """(2, 7) lower and upper bounds of the joints, in the order of :data:`JOINTS`."""
    pt, wr, rl = arm.pan_tilt_limit_rad, arm.wrist_limit_rad, arm.roll_limit_rad
    lo, hi = arm.insertion_range_m
    return np.array([[-pt, -pt, lo, -rl, -wr, -wr, 0.0], [pt, pt, hi, rl, wr, wr, arm.max_jaw_rad]])


def clamp(arm: ArmGeometry, q) -> np.ndarray:
    """``q`` (7,) clipped joint by joint to the arm's limits (a new array)."""
    lim = joint_limits(arm)
    return np.clip(_check_q(q), lim[0], lim[1])


def within_limits(arm: ArmGeometry, q) -> bool:
    """Whether every joint of ``q`` (7,) lies within the arm's limits (bounds included)."""
    lim = joint_limits(arm)
    q = _check_q(q)
    return bool(np.all(q >= lim[0]) and np.all(q <= lim[1]))


def _base_rotation(arm: ArmGeometry, pan: float, tilt: float) -> np.ndarray:
    return arm.R_rcm @ rot_y(pan) @ rot_x(tilt)


def fk_tool(arm: ArmGeometry, q) -> np.ndarray:
    """(4, 4) ^W T_O, the instrument's ``object2world`` at joints ``q`` (7,).

    The shaft direction is u = R_rcm·R_y(pan)·R_x(tilt)·e_z, the orientation
    R_rcm·R_y(pan)·R_x(tilt)·R_z(roll) (so O's +z is u) and the tip r − insertion·u.
    Any ``q`` is accepted (no clipping): the shaft line passes through the RCM by construction.
    """
    q = _check_q(q)
    R = _base_rotation(arm, q[0], q[1]) @ rot_z(q[3])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = arm.rcm - q[2] * R[:, 2]
    return T


def tool_to_ee(arm: ArmGeometry, pitch: float, yaw: float) -> np.ndarray:
    """(4, 4) ^O T_E(pitch, yaw) (rad): the jaws turned about x at the yaw axis, then everything
    about y at the pitch pivot, as build_tool articulates its jaws."""
    yaw_z, pitch_z = _pivots(arm)
    Ry, Rx = rot_y(pitch), rot_x(yaw)
    p_y, p_p = np.array([0.0, 0.0, yaw_z]), np.array([0.0, 0.0, pitch_z])
    T = np.eye(4)
    T[:3, :3] = Ry @ Rx
    T[:3, 3] = Ry @ (p_y - p_p - Rx @ p_y) + p_p
    return T


def fk(arm: ArmGeometry, q) -> np.ndarray:
    """(4, 4) ^W T_E, the end-effector (jaw) frame at joints ``q`` (7,): fk_tool · tool_to_ee."""
    q = _check_q(q)
    return fk_tool(arm, q) @ tool_to_ee(arm, q[4], q[5])


def grasp_point_E(arm: ArmGeometry) -> np.ndarray:
    """(3,) the grasp point in E (m): on the jaw axis between the jaws, 70 % of the jaw length
    back from the jaw root, where :func:`~surgical3d.assets.instruments.hold_in_jaws` grips."""
    spec = TOOLS[arm.tool]
    return np.array([0.0, 0.0, (spec.jaw_length + 0.0015 - 0.7 * spec.jaw_length) * arm.scale])


def shaft_distance_to_rcm(arm: ArmGeometry, q) -> float:
    """Distance (m) of the RCM from the shaft line of ``fk_tool(arm, q)``: zero up to rounding."""
    T = fk_tool(arm, q)
    z = T[:3, 2]
    d = arm.rcm - T[:3, 3]
    return float(np.linalg.norm(d - np.dot(d, z) * z))


def rotation_log(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (axis · angle, angle in [0, π]) of the rotation matrix ``R`` (3, 3)."""
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin_a = float(np.linalg.norm(w))
    cos_a = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.atan2(sin_a, cos_a)
    if angle < 1e-6:
        return w * (1.0 + angle * angle / 6.0)  # sin(a) / a, to second order
    if angle < math.pi - 1e-6:
        return w * (angle / sin_a)
    # Near π the skew part vanishes: the axis comes from the symmetric part (R + I) / 2 = a·aᵀ.
    S = (R + np.eye(3)) / 2.0
    k = int(np.argmax(np.diag(S)))
    axis = S[:, k] / math.sqrt(max(S[k, k], 1e-300))
    if np.dot(axis, w) < 0:
        axis = -axis
    return axis * angle


def _pose_error(T_target: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(6,) error [position (m); rotation vector of R_target·Rᵀ (rad)] and its two norms."""
    e_p = T_target[:3, 3] - T[:3, 3]
    e_r = rotation_log(T_target[:3, :3] @ T[:3, :3].T)
    return np.concatenate([e_p, e_r]), float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))


def jacobian(arm: ArmGeometry, q) -> np.ndarray:
    """(6, 6) geometric Jacobian of ^W T_E in world axes: rows (linear velocity of E's origin in
    m, angular velocity in rad) per unit rate of the six pose joints (pan … wrist_yaw)."""
    q = _check_q(q)
    yaw_z, pitch_z = _pivots(arm)
    T_O = fk_tool(arm, q)
    p_E = (T_O @ tool_to_ee(arm, q[4], q[5]))[:3, 3]
    R_O = T_O[:3, :3]
    pivot = T_O[:3, 3] + pitch_z * R_O[:, 2]
    Ry = rot_y(q[4])
    yaw_pt = T_O[:3, :3] @ (np.array([0.0, 0.0, pitch_z]) + Ry @ np.array([0.0, 0.0, yaw_z - pitch_z])) + T_O[:3, 3]
    axes = [
        (arm.R_rcm[:, 1], arm.rcm),  # pan: base y through the RCM
        ((arm.R_rcm @ rot_y(q[0]))[:, 0], arm.rcm),  # tilt: x after pan, through the RCM
        None,  # insertion: slides along -u
        (R_O[:, 2], T_O[:3, 3]),  # roll: the shaft axis
        (R_O[:, 1], pivot),  # pitch: O's y through the pitch pivot
        (R_O @ Ry[:, 0], yaw_pt),  # yaw: x turned by the pitch, through the yaw axis
    ]
    J = np.zeros((6, 6))
    for i, ax in enumerate(axes):
        if ax is None:
            J[:3, i] = -R_O[:, 2]
            continue
        w, c = ax
        J[:3, i] = np.cross(w, p_E - c)
        J[3:, i] = w
    return J


def _closed_form(arm: ArmGeometry, T_target: np.ndarray, q_init: np.ndarray) -> np.ndarray | None:
    """The exact joints reaching ``T_target`` that break the limits least (then nearest to
    ``q_init``), not clipped; None where the geometry is degenerate (the yaw axis through the RCM).

    The yaw axis point Y = T_target·p_y and the yaw axis a = R_E·e_x are known. The shaft, the
    link from the pitch pivot P to Y and the yaw axis all lie in one plane through the RCM, and
    the link (length L_wrist·s) is perpendicular to a in it: that places P, so the shaft line
    (through the RCM and P), the insertion and then pan, tilt, yaw, pitch and roll follow."""
    yaw_z, pitch_z = _pivots(arm)
    wrist = pitch_z - yaw_z
    R_E = T_target[:3, :3]
    Y = R_E @ np.array([0.0, 0.0, yaw_z]) + T_target[:3, 3]
    a = R_E[:, 0]
    m = Y - arm.rcm
    n = np.cross(a, m)
    if np.linalg.norm(n) <= 1e-12 * max(float(np.linalg.norm(m)), 1e-300):
        return None
    v0 = np.cross(n / np.linalg.norm(n), a)
    v0 /= np.linalg.norm(v0)
    lim = joint_limits(arm)
    best, best_key = None, (math.inf, math.inf)
    for v in (v0, -v0):
        P = Y + wrist * v
        r = arm.rcm - P
        c = float(np.linalg.norm(r))
        if c <= 1e-12:
            continue
        u = r / c
        w_b = arm.R_rcm.T @ u
        tilt = math.atan2(-w_b[1], math.hypot(w_b[0], w_b[2]))
        pan = math.atan2(w_b[0], w_b[2])
        v_E = R_E.T @ v
        yaw = math.atan2(v_E[1], v_E[2])
        N = R_E @ rot_x(yaw).T  # = R_O·R_y(pitch)
        n_u = N.T @ u
        pitch = math.atan2(-n_u[0], n_u[2])
        R_O = N @ rot_y(pitch).T
        M = _base_rotation(arm, pan, tilt).T @ R_O
        roll0 = math.atan2(M[1, 0], M[0, 0])
        rolls = [roll0 + k * 2 * math.pi for k in (-1, 0, 1)]
        roll = min(rolls, key=lambda x: (max(abs(x) - arm.roll_limit_rad, 0.0), abs(x - q_init[3])))
        q = np.array([pan, tilt, c + pitch_z, roll, pitch, yaw, q_init[6]])
        violation = float(np.sum(np.maximum(lim[0] - q, 0) + np.maximum(q - lim[1], 0)))
        key = (violation, float(np.linalg.norm(q[:6] - q_init[:6])))
        if key < best_key:
            best, best_key = q, key
    return best


def ik(
    arm: ArmGeometry,
    T_target,
    q_init,
    *,
    iters: int = 20,
    damping: float = 1e-4,
    tol: float = 1e-10,
) -> IKResult:
    """Joints (7,) within the limits whose :func:`fk` reaches ``T_target`` (4, 4) ^W T_E.

    A closed form gives the exact solution: the RCM and the target's yaw axis place the pitch
    pivot, hence the shaft line and the insertion; the rotations then split into pan, tilt, roll,
    pitch and yaw. Where that solution breaks a limit it is clipped and refined by damped least
    squares (Levenberg–Marquardt on the six pose joints with the geometric :func:`jacobian`, the
    error [position / POS_WEIGHT_M; rotation vector of R_target·Rᵀ], joints clipped each step,
    ``damping`` the initial λ, at most ``iters`` steps), ending at a locally closest pose the
    limits allow. ``q_init`` (7,; clipped to the limits first) picks among solutions, is the
    start where the closed form is degenerate, and gives the jaw, copied unchanged.
    ``converged`` is whether both errors are within ``tol`` (m, rad); when it is False the caller
    records ``fk(arm, result.q)``, the pose actually achieved (every recorded action realisable).
    """
    T_target = _check_pose(T_target, "T_target")
    q_init = clamp(arm, q_init)
    lim = joint_limits(arm)
    q0 = _closed_form(arm, T_target, q_init)
    q = q_init.copy() if q0 is None else np.clip(q0, lim[0], lim[1])
    weight = np.array([1.0 / POS_WEIGHT_M] * 3 + [1.0] * 3)

    def cost(q: np.ndarray) -> tuple[np.ndarray, float, float, float]:
        e, ep, er = _pose_error(T_target, fk(arm, q))
        we = weight * e
        return we, ep, er, float(we @ we)

    we, ep, er, c = cost(q)
    lam = damping
    it = 0
    while it < iters and not (ep <= tol and er <= tol):
        it += 1
        J = weight[:, None] * jacobian(arm, q)
        step = np.linalg.solve(J.T @ J + lam * lam * np.eye(6), J.T @ we)
        q_new = q.copy()
        q_new[:6] = np.clip(q[:6] + step, lim[0, :6], lim[1, :6])
        we_n, ep_n, er_n, c_n = cost(q_new)
        if c_n < c:
            q, we, ep, er, c = q_new, we_n, ep_n, er_n, c_n
            lam = lam * 0.1
        else:
            lam = max(lam * 10.0, 1e-6)
            if lam > 1e6:
                break
    return IKResult(q=q, converged=bool(ep <= tol and er <= tol), pos_err_m=ep, rot_err_rad=er, iterations=it)


def arm_through(
    tool: str, scale: float, object2world, rcm_distance_m: float, **limits
) -> tuple[ArmGeometry, np.ndarray]:
    """The arm holding ``tool`` posed at ``object2world`` (4, 4) ^W T_O (as the composer placed
    it) with its RCM ``rcm_distance_m`` up the shaft from the tip, and its joints q0 (7,):
    (0, 0, rcm_distance_m, 0, 0, 0, 0), for which ``fk_tool(arm, q0)`` is ``object2world``.
    The base frame is the tool's own orientation, so pan and tilt swing the shaft about the
    composer's direction. ``limits``: the other :class:`ArmGeometry` fields (insertion range,
    angle limits); ``rcm_distance_m`` must lie in the insertion range."""
    T = _check_pose(object2world, "object2world")
    R = T[:3, :3]
    rcm = T[:3, 3] + rcm_distance_m * R[:, 2]
    arm = ArmGeometry(tool=tool, scale=scale, rcm=rcm, R_rcm=R, **limits)
    lo, hi = arm.insertion_range_m
    if not lo <= rcm_distance_m <= hi:
        raise ValueError(f"rcm_distance_m = {rcm_distance_m!r}: must be in the insertion range [{lo:.6g}, {hi:.6g}] m")
    return arm, np.array([0.0, 0.0, float(rcm_distance_m), 0.0, 0.0, 0.0, 0.0])
