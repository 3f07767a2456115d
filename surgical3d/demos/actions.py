"""Endoscope-centric relative actions and the robot state (the paper's eq. 3), numpy float64.

Frames: ``C_t`` is the left-camera (endoscope, OpenCV axes) pose ``cam2world_left`` at step t,
``T_s`` the end-effector pose ^W T_E of an arm at step s, and ``E_{s|t} = C_t^-1 · T_s`` that pose
in the endoscope frame at t. Per arm the action at t is 7 numbers::

    a_t = [tr_{t+1|t} - tr_{t|t},                  # metres, in the axes of C_t
           euler_xyz(R_{t|t}^T · R_{t+1|t}),       # rad, the rotation in the tool frame at t
           jaw_{t+1}]                              # rad, the absolute jaw angle to reach

Translations are relative to the endoscope and rotations relative to the tool (SRT's
"hybrid-relative" form), so a constant error B in the measured tool poses (Ê = B·E) leaves the
rotation deltas unchanged and only turns the translation deltas by R_B. Euler angles are intrinsic
x-y'-z'': R = R_x(a) · R_y(b) · R_z(c), b in [-90°, 90°].

A chunk of k actions predicted at t is anchored either ``"step"`` (consecutive deltas, eq. 3:
a_{t+j} = E_{t+j+1} ⊖ E_{t+j}) or ``"chunk_start"`` (SRT-style: a_{t+j} = E_{t+j+1} ⊖ E_t).
Averaging chunks predicted at different t is only valid for ``"step"``; ``"chunk_start"`` chunks
must go through :func:`chunk_to_absolute` first.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

ACTION_NAMES_PER_ARM = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "jaw")
#: Position in the endoscope frame, the first two columns of R flattened column-major (the 6D
#: rotation representation), and the jaw angle in rad.
STATE_NAMES_PER_ARM = ("x", "y", "z", "r6d_0", "r6d_1", "r6d_2", "r6d_3", "r6d_4", "r6d_5", "jaw")
ACTION_DIM_PER_ARM = len(ACTION_NAMES_PER_ARM)
STATE_DIM_PER_ARM = len(STATE_NAMES_PER_ARM)
ANCHORS = ("step", "chunk_start")

#: Below this |cos b| the Euler decomposition is at gimbal lock: c is set to 0 and a absorbs a + c.
_GIMBAL_EPS = 1e-12
#: A 6D rotation column shorter than this (or columns this close to parallel) is no rotation.
_DEGENERATE_EPS = 1e-9


def _shape_error(func: str, name: str, expected: str, arr: NDArray) -> ValueError:
    return ValueError(f"{func}: {name} must have shape {expected}, got {tuple(arr.shape)}")


def _arm_names(n_arms: int, per_arm: tuple[str, ...], func: str) -> tuple[str, ...]:
    if isinstance(n_arms, bool) or not isinstance(n_arms, (int, np.integer)) or n_arms < 1:
        raise ValueError(f"{func}: n_arms must be an integer >= 1, got {n_arms!r}")
    return tuple(f"psm{i + 1}.{name}" for i in range(int(n_arms)) for name in per_arm)


def action_names(n_arms: int) -> tuple[str, ...]:
    """Feature names of the action vector: ``("psm1.dx", …, "psm1.jaw", "psm2.dx", …)``."""
    return _arm_names(n_arms, ACTION_NAMES_PER_ARM, "action_names")


def state_names(n_arms: int) -> tuple[str, ...]:
    """Feature names of the state vector: ``("psm1.x", …, "psm1.r6d_5", "psm1.jaw", …)``."""
    return _arm_names(n_arms, STATE_NAMES_PER_ARM, "state_names")


# --- Euler angles ---------------------------------------------------------------------------


def matrix_from_euler_xyz(euler: ArrayLike) -> F64:
    """R = R_x(a) · R_y(b) · R_z(c) for ``euler = (a, b, c)`` in rad: (..., 3) -> (..., 3, 3)."""
    e = np.asarray(euler, dtype=np.float64)
    if e.ndim < 1 or e.shape[-1] != 3:
        raise _shape_error("matrix_from_euler_xyz", "euler", "(..., 3)", e)
    ca, cb, cc = np.cos(e[..., 0]), np.cos(e[..., 1]), np.cos(e[..., 2])
    sa, sb, sc = np.sin(e[..., 0]), np.sin(e[..., 1]), np.sin(e[..., 2])
    R = np.empty((*e.shape[:-1], 3, 3), dtype=np.float64)
    R[..., 0, 0] = cb * cc
    R[..., 0, 1] = -cb * sc
    R[..., 0, 2] = sb
    R[..., 1, 0] = ca * sc + sa * sb * cc
    R[..., 1, 1] = ca * cc - sa * sb * sc
    R[..., 1, 2] = -sa * cb
    R[..., 2, 0] = sa * sc - ca * sb * cc
    R[..., 2, 1] = sa * cc + ca * sb * sc
    R[..., 2, 2] = ca * cb
    return R


def euler_xyz_from_matrix(R: ArrayLike) -> F64:
    """The intrinsic x-y'-z'' angles (a, b, c) of rotation matrices: (..., 3, 3) -> (..., 3), with
    a, c in (-π, π] and b in [-π/2, π/2]; at gimbal lock (|b| = π/2) c = 0."""
    M = np.asarray(R, dtype=np.float64)
    if M.ndim < 2 or M.shape[-2:] != (3, 3):
        raise _shape_error("euler_xyz_from_matrix", "R", "(..., 3, 3)", M)
    cos_b = np.hypot(M[..., 0, 0], M[..., 0, 1])
    b = np.arctan2(M[..., 0, 2], cos_b)
    regular = cos_b > _GIMBAL_EPS
    a = np.where(regular, np.arctan2(-M[..., 1, 2], M[..., 2, 2]), np.arctan2(M[..., 2, 1], M[..., 1, 1]))
    c = np.where(regular, np.arctan2(-M[..., 0, 1], M[..., 0, 0]), 0.0)
    return np.stack([a, b, c], axis=-1)


# --- pose deltas ----------------------------------------------------------------------------


def _rigid_inverse(T: F64) -> F64:
    """The inverse of rigid transforms (..., 4, 4), exact to rounding (no general inverse)."""
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _pose_delta(E_from: F64, E_to: F64) -> F64:
    """E_to ⊖ E_from = [tr_to - tr_from, euler_xyz(R_from^T R_to)]: (..., 4, 4) x2 -> (..., 6)."""
    dR = np.swapaxes(E_from[..., :3, :3], -1, -2) @ E_to[..., :3, :3]
    return np.concatenate([E_to[..., :3, 3] - E_from[..., :3, 3], euler_xyz_from_matrix(dR)], axis=-1)


def _apply_delta(E_from: F64, delta: F64) -> F64:
    """E_from ⊕ delta = (R_from · R(euler), tr_from + Δtr): (..., 4, 4), (..., 6) -> (..., 4, 4)."""
    out = np.zeros(np.broadcast_shapes(E_from.shape, (*delta.shape[:-1], 4, 4)), dtype=np.float64)
    out[..., :3, :3] = E_from[..., :3, :3] @ matrix_from_euler_xyz(delta[..., 3:6])
    out[..., :3, 3] = E_from[..., :3, 3] + delta[..., :3]
    out[..., 3, 3] = 1.0
    return out


def _check_poses(func: str, name: str, E: ArrayLike, expected: str, ndim: int) -> F64:
    arr = np.asarray(E, dtype=np.float64)
    if arr.ndim != ndim or arr.shape[-2:] != (4, 4):
        raise _shape_error(func, name, expected, arr)
    return arr


def _check_actions(func: str, name: str, actions: ArrayLike, n_arms: int, lead: str) -> F64:
    """``actions`` of shape (*lead, 7·n_arms), ``lead`` being "" or "T, " / "k, "."""
    arr = np.asarray(actions, dtype=np.float64)
    if arr.ndim != (2 if lead else 1) or arr.shape[-1] != ACTION_DIM_PER_ARM * n_arms:
        expected = f"({lead}{ACTION_DIM_PER_ARM * n_arms}{',' if not lead else ''}) for {n_arms} arm(s)"
        raise _shape_error(func, name, expected, arr)
    return arr


def _check_anchor(func: str, anchor: str) -> None:
    if anchor not in ANCHORS:
        raise ValueError(f"{func}: anchor must be one of {list(ANCHORS)}, got {anchor!r}")


# --- actions --------------------------------------------------------------------------------


def encode_actions(cam2world_left: ArrayLike, tool_world: ArrayLike, jaw: ArrayLike) -> F64:
    """The relative actions of a recorded episode of T+1 states: (T, 7·n_arms).

    ``cam2world_left``: (T+1, 4, 4) the left-camera pose per step, or (4, 4) for a static camera;
    ``tool_world``: (T+1, n_arms, 4, 4) the end-effector poses ^W T_E; ``jaw``: (T+1, n_arms) rad.
    Row t holds, per arm, [tr_{t+1|t} - tr_t (m, C_t axes), euler_xyz(R_t^T R_{t+1|t}), jaw_{t+1}].
    """
    func = "encode_actions"
    T_w = _check_poses(func, "tool_world", tool_world, "(T+1, n_arms, 4, 4)", 4)
    steps, n_arms = T_w.shape[:2]
    if steps < 2:
        raise _shape_error(func, "tool_world", "(T+1, n_arms, 4, 4) with T >= 1", T_w)
    j = np.asarray(jaw, dtype=np.float64)
    if j.shape != (steps, n_arms):
        raise _shape_error(func, "jaw", f"(T+1, n_arms) = {(steps, n_arms)}", j)
    C = np.asarray(cam2world_left, dtype=np.float64)
    if C.shape == (4, 4):
        C = np.broadcast_to(C, (steps, 4, 4))
    elif C.shape != (steps, 4, 4):
        raise _shape_error(func, "cam2world_left", f"(4, 4) or (T+1, 4, 4) = {(steps, 4, 4)}", C)
    C_inv = _rigid_inverse(C[:-1])[:, None]  # (T, 1, 4, 4): the endoscope frame at t
    delta = _pose_delta(C_inv @ T_w[:-1], C_inv @ T_w[1:])  # (T, n_arms, 6)
    return np.concatenate([delta, j[1:, :, None]], axis=-1).reshape(steps - 1, ACTION_DIM_PER_ARM * n_arms)


def decode_action(E_t_cam: ArrayLike, action: ArrayLike) -> tuple[F64, F64]:
    """The targets of one action: (E_{t+1} in the camera frame at t (n_arms, 4, 4), jaw (n_arms,)).

    ``E_t_cam``: (n_arms, 4, 4) the (measured) tool poses in the camera frame at t;
    ``action``: (7·n_arms,). R_target = R_t · R(euler), tr_target = tr_t + Δtr.
    """
    E = _check_poses("decode_action", "E_t_cam", E_t_cam, "(n_arms, 4, 4)", 3)
    n_arms = E.shape[0]
    a = _check_actions("decode_action", "action", action, n_arms, "").reshape(n_arms, 7)
    return _apply_delta(E, a[:, :6]), a[:, 6].copy()


def integrate_actions(E0_cam: ArrayLike, actions: ArrayLike) -> F64:
    """Replay T ``"step"`` actions from E_0 under a static camera: (T+1, n_arms, 4, 4), row 0 = E_0.

    ``E0_cam``: (n_arms, 4, 4) in the camera frame; ``actions``: (T, 7·n_arms).
    """
    E0 = _check_poses("integrate_actions", "E0_cam", E0_cam, "(n_arms, 4, 4)", 3)
    n_arms = E0.shape[0]
    a = _check_actions("integrate_actions", "actions", actions, n_arms, "T, ")
    a = a.reshape(a.shape[0], n_arms, 7)
    out = np.empty((a.shape[0] + 1, n_arms, 4, 4), dtype=np.float64)
    out[0] = E0
    for t in range(a.shape[0]):
        out[t + 1] = _apply_delta(out[t], a[t, :, :6])
    return out


# --- chunk anchoring ------------------------------------------------------------------------


def chunk_to_absolute(E_t_cam: ArrayLike, chunk: ArrayLike, anchor: str = "step") -> F64:
    """The poses a chunk predicted at t reaches, E_{t+1} … E_{t+k} in the camera frame at t:
    (k, n_arms, 4, 4). ``E_t_cam``: (n_arms, 4, 4); ``chunk``: (k, 7·n_arms). The jaws are the
    chunk's ``jaw`` columns under either anchor (they are absolute)."""
    func = "chunk_to_absolute"
    _check_anchor(func, anchor)
    E = _check_poses(func, "E_t_cam", E_t_cam, "(n_arms, 4, 4)", 3)
    n_arms = E.shape[0]
    a = _check_actions(func, "chunk", chunk, n_arms, "k, ")
    if anchor == "step":
        return integrate_actions(E, a)[1:]
    d = a.reshape(a.shape[0], n_arms, 7)[..., :6]
    return _apply_delta(E[None], d)


def absolute_to_chunk(E_t_cam: ArrayLike, poses: ArrayLike, jaws: ArrayLike, anchor: str = "step") -> F64:
    """The chunk (k, 7·n_arms) that reaches ``poses`` (k, n_arms, 4, 4) = E_{t+1} … E_{t+k} and
    ``jaws`` (k, n_arms) from ``E_t_cam`` (n_arms, 4, 4), all in the camera frame at t; the inverse
    of :func:`chunk_to_absolute`."""
    func = "absolute_to_chunk"
    _check_anchor(func, anchor)
    E = _check_poses(func, "E_t_cam", E_t_cam, "(n_arms, 4, 4)", 3)
    n_arms = E.shape[0]
    P = _check_poses(func, "poses", poses, "(k, n_arms, 4, 4)", 4)
    if P.shape[1] != n_arms:
        raise _shape_error(func, "poses", f"(k, n_arms, 4, 4) with n_arms = {n_arms}", P)
    k = P.shape[0]
    j = np.asarray(jaws, dtype=np.float64)
    if j.shape != (k, n_arms):
        raise _shape_error(func, "jaws", f"(k, n_arms) = {(k, n_arms)}", j)
    start = np.concatenate([E[None], P[:-1]]) if anchor == "step" else np.broadcast_to(E, P.shape)
    delta = _pose_delta(start, P)
    return np.concatenate([delta, j[..., None]], axis=-1).reshape(k, ACTION_DIM_PER_ARM * n_arms)


# --- state ----------------------------------------------------------------------------------


def encode_state(E_cam: ArrayLike, jaw: ArrayLike) -> F64:
    """The robot state: (..., n_arms, 4, 4) tool poses in the camera frame and (..., n_arms) jaws
    -> (..., 10·n_arms) = per arm [x, y, z, R[:, 0], R[:, 1], jaw]."""
    E = np.asarray(E_cam, dtype=np.float64)
    if E.ndim < 3 or E.shape[-2:] != (4, 4):
        raise _shape_error("encode_state", "E_cam", "(..., n_arms, 4, 4)", E)
    j = np.asarray(jaw, dtype=np.float64)
    if j.shape != E.shape[:-2]:
        raise _shape_error("encode_state", "jaw", f"(..., n_arms) = {E.shape[:-2]}", j)
    r6d = np.swapaxes(E[..., :3, :2], -1, -2).reshape(*E.shape[:-2], 6)  # column-major
    state = np.concatenate([E[..., :3, 3], r6d, j[..., None]], axis=-1)
    return state.reshape(*E.shape[:-3], STATE_DIM_PER_ARM * E.shape[-3])


def decode_state(state: ArrayLike) -> tuple[F64, F64]:
    """The inverse of :func:`encode_state`: (..., 10·n_arms) -> (E (..., n_arms, 4, 4), jaw
    (..., n_arms)). The 6D rotation is orthonormalised by Gram-Schmidt (Zhou et al. 2019), so a
    predicted, not exactly orthonormal, state still gives a rotation."""
    s = np.asarray(state, dtype=np.float64)
    if s.ndim < 1 or s.shape[-1] == 0 or s.shape[-1] % STATE_DIM_PER_ARM:
        raise _shape_error("decode_state", "state", "(..., 10 * n_arms)", s)
    s = s.reshape(*s.shape[:-1], s.shape[-1] // STATE_DIM_PER_ARM, STATE_DIM_PER_ARM)
    c0, c1 = s[..., 3:6], s[..., 6:9]
    n0 = np.linalg.norm(c0, axis=-1, keepdims=True)
    b0 = c0 / np.maximum(n0, _DEGENERATE_EPS)
    c1 = c1 - np.sum(b0 * c1, axis=-1, keepdims=True) * b0
    n1 = np.linalg.norm(c1, axis=-1, keepdims=True)
    if np.any(n0 < _DEGENERATE_EPS) or np.any(n1 < _DEGENERATE_EPS):
        raise ValueError(
            "decode_state: the 6D rotation columns r6d_0..2 and r6d_3..5 must be non-zero and not parallel"
        )
    b1 = c1 / n1
    E = np.zeros((*s.shape[:-1], 4, 4), dtype=np.float64)
    E[..., :3, 0], E[..., :3, 1], E[..., :3, 2] = b0, b1, np.cross(b0, b1)
    E[..., :3, 3] = s[..., :3]
    E[..., 3, 3] = 1.0
    return E, s[..., 9].copy()
