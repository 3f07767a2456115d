"""Endoscope-centric relative actions (POLICY.md §4.6, acceptance checks A1 and A2): Euler angles
against an independent rotation reference, the 1000-step round trip, chunk anchoring, the
kinematic-offset invariance and the robot state."""

from __future__ import annotations

import numpy as np
import pytest

from surgical3d.demos.actions import (
    absolute_to_chunk,
    action_names,
    chunk_to_absolute,
    decode_action,
    decode_state,
    encode_actions,
    encode_state,
    euler_xyz_from_matrix,
    integrate_actions,
    matrix_from_euler_xyz,
    state_names,
)

DEG = np.pi / 180


# --- independent references (plain trigonometry, Rodrigues, general matrix inverse) ----------


def rot_x(a: float) -> np.ndarray:
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def rot_y(b: float) -> np.ndarray:
    return np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])


def rot_z(c: float) -> np.ndarray:
    return np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def rotation_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """The angle between rotations, from ||R1 - R2||_F = 2√2 sin(θ/2) (accurate near 0)."""
    return 2 * np.arcsin(np.minimum(np.linalg.norm(R1 - R2, axis=(-2, -1)) / (2 * np.sqrt(2)), 1.0))


def random_rotation(rng: np.random.Generator, max_angle: float = np.pi) -> np.ndarray:
    return rodrigues(rng.normal(size=3), rng.uniform(0, max_angle))


def random_trajectory(rng: np.random.Generator, steps: int, n_arms: int) -> np.ndarray:
    """(steps, n_arms, 4, 4) world poses; per step ≤ 5 mm and ≤ 10°."""
    T = np.empty((steps, n_arms, 4, 4))
    for i in range(n_arms):
        T[0, i] = rigid(random_rotation(rng), rng.uniform(-0.05, 0.05, 3))
        for s in range(1, steps):
            d = rng.normal(size=3)
            d *= rng.uniform(0, 0.005) / np.linalg.norm(d)
            dR = rodrigues(rng.normal(size=3), rng.uniform(0, 10 * DEG))
            T[s, i] = rigid(dR @ T[s - 1, i, :3, :3], T[s - 1, i, :3, 3] + d)
    return T


@pytest.fixture(scope="module")
def episode():
    """A static camera, 1001 poses of 2 arms (1000 actions) and their jaws, seeded."""
    rng = np.random.default_rng(16)
    cam = rigid(random_rotation(rng), rng.uniform(-0.1, 0.1, 3))
    tools = random_trajectory(rng, 1001, 2)
    jaw = rng.uniform(0, 60 * DEG, (1001, 2))
    E_cam = np.linalg.inv(cam) @ tools  # the reference endoscope-frame poses, general inverse
    return cam, tools, jaw, E_cam


# --- Euler angles --------------------------------------------------------------------------


def test_euler_matrix_is_rx_ry_rz_built_by_hand():
    rng = np.random.default_rng(1)
    e = rng.uniform(-np.pi, np.pi, (4, 5, 3))
    e[..., 1] /= 2
    R = matrix_from_euler_xyz(e)
    assert R.shape == (4, 5, 3, 3) and R.dtype == np.float64
    for idx in np.ndindex(4, 5):
        a, b, c = e[idx]
        np.testing.assert_allclose(R[idx], rot_x(a) @ rot_y(b) @ rot_z(c), rtol=0, atol=1e-14)


def test_euler_matches_scipy_intrinsic_xyz():
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    rng = np.random.default_rng(2)
    e = rng.uniform(-80 * DEG, 80 * DEG, (500, 3))
    np.testing.assert_allclose(matrix_from_euler_xyz(e), Rotation.from_euler("XYZ", e).as_matrix(), rtol=0, atol=1e-14)
    # and scipy's matrices decompose back to the same angles
    np.testing.assert_allclose(euler_xyz_from_matrix(Rotation.from_euler("XYZ", e).as_matrix()), e, rtol=0, atol=1e-12)


def test_euler_round_trip_below_80_degrees():
    rng = np.random.default_rng(3)
    e = rng.uniform(-80 * DEG, 80 * DEG, (2000, 3))
    np.testing.assert_allclose(euler_xyz_from_matrix(matrix_from_euler_xyz(e)), e, rtol=0, atol=1e-12)
    # any rotation (not only small ones) goes matrix -> angles -> the same matrix
    R = np.stack([random_rotation(rng) for _ in range(200)])
    back = matrix_from_euler_xyz(euler_xyz_from_matrix(R))
    assert rotation_angle(back, R).max() < 1e-12


@pytest.mark.parametrize("b", [90 * DEG, -90 * DEG])
def test_euler_at_gimbal_lock_still_gives_the_rotation(b):
    R = rot_x(0.3) @ rot_y(b) @ rot_z(-0.7)
    e = euler_xyz_from_matrix(R)
    assert e[2] == 0.0 and abs(e[1] - b) < 1e-7
    np.testing.assert_allclose(matrix_from_euler_xyz(e), R, rtol=0, atol=1e-12)


# --- actions -------------------------------------------------------------------------------


def test_one_step_actions_are_in_camera_axes_and_tool_frame():
    """Camera turned 90° about world z: a 1 mm world +x move is -1 mm along camera y; a 10° turn
    about the tool's own x axis is droll = 10°; the jaw is the one at t+1."""
    cam = rigid(rot_z(90 * DEG), [0.01, 0.02, 0.03])
    R0 = rot_y(0.4) @ rot_z(-0.2)
    tools = np.stack([rigid(R0, [0.0, 0.0, 0.1]), rigid(R0 @ rot_x(10 * DEG), [0.001, 0.0, 0.1])])[:, None]
    a = encode_actions(cam, tools, np.array([[0.1], [0.3]]))
    np.testing.assert_allclose(a, [[0.0, -0.001, 0.0, 10 * DEG, 0.0, 0.0, 0.3]], rtol=0, atol=1e-15)


def test_encode_integrate_round_trip_1000_steps_two_arms(episode):
    cam, tools, jaw, E_cam = episode
    a = encode_actions(cam, tools, jaw)
    assert a.shape == (1000, 14) and a.dtype == np.float64
    per_arm = a.reshape(1000, 2, 7)
    assert np.linalg.norm(per_arm[..., :3], axis=-1).max() <= 0.005
    assert rotation_angle(matrix_from_euler_xyz(per_arm[..., 3:6]), np.eye(3)).max() <= 10 * DEG + 1e-12
    np.testing.assert_array_equal(per_arm[..., 6], jaw[1:])
    replay = integrate_actions(E_cam[0], a)
    assert replay.shape == (1001, 2, 4, 4)
    assert np.linalg.norm(replay[..., :3, 3] - E_cam[..., :3, 3], axis=-1).max() <= 1e-9
    assert rotation_angle(replay[..., :3, :3], E_cam[..., :3, :3]).max() <= 1e-9


def test_moving_camera_decodes_to_the_next_pose_in_the_frame_at_t():
    rng = np.random.default_rng(4)
    cams = random_trajectory(rng, 41, 1)[:, 0]
    tools = random_trajectory(rng, 41, 2)
    jaw = rng.uniform(0, 1, (41, 2))
    a = encode_actions(cams, tools, jaw)
    for t in range(40):
        C_inv = np.linalg.inv(cams[t])
        E_next, j = decode_action(C_inv @ tools[t], a[t])
        np.testing.assert_allclose(E_next, C_inv @ tools[t + 1], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(j, jaw[t + 1])


def test_anchors_agree_after_conversion(episode):
    cam, tools, jaw, E_cam = episode
    step_actions = encode_actions(cam, tools, jaw)
    t, k = 300, 100
    E_t, poses, jaws = E_cam[t], E_cam[t + 1 : t + k + 1], jaw[t + 1 : t + k + 1]
    step_chunk = step_actions[t : t + k]
    # "step": the chunk is eq. 3's consecutive deltas and reaches the true poses
    np.testing.assert_allclose(absolute_to_chunk(E_t, poses, jaws, "step"), step_chunk, rtol=0, atol=1e-12)
    reached = chunk_to_absolute(E_t, step_chunk, "step")
    assert np.abs(reached - poses).max() <= 1e-12
    # "chunk_start": every entry is relative to E_t (translation = tr_{t+j+1} - tr_t) ...
    start_chunk = absolute_to_chunk(E_t, poses, jaws, "chunk_start")
    per_arm = start_chunk.reshape(k, 2, 7)
    np.testing.assert_allclose(per_arm[..., :3], poses[..., :3, 3] - E_t[:, :3, 3], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(per_arm[..., 6], jaws)
    np.testing.assert_allclose(start_chunk[0], step_chunk[0], rtol=0, atol=1e-15)
    assert np.abs(start_chunk[1:] - step_chunk[1:]).max() > 1e-3  # really a different encoding
    # ... and converts to the same absolute poses as the "step" chunk
    assert np.abs(chunk_to_absolute(E_t, start_chunk, "chunk_start") - reached).max() <= 1e-12


def test_constant_camera_pose_error_leaves_relative_actions_invariant(episode):
    """Ĉ = C·B⁻¹, so the measured tool poses are Ê = B·E: the rotation deltas stay, the
    translation deltas turn by R_B, the absolute poses shift (POLICY.md A2)."""
    cam, tools, jaw, E_cam = episode
    B = rigid(rodrigues(np.array([0.3, -0.5, 0.8]), 5.5 * DEG), [0.003, -0.004, 0.0])  # 5 mm, 5.5°
    clean = encode_actions(cam, tools, jaw).reshape(1000, 2, 7)
    biased = encode_actions(cam @ np.linalg.inv(B), tools, jaw).reshape(1000, 2, 7)
    np.testing.assert_allclose(biased[..., 3:], clean[..., 3:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(biased[..., :3], clean[..., :3] @ B[:3, :3].T, rtol=0, atol=1e-12)
    assert np.abs(biased[..., :3] - clean[..., :3]).max() > 1e-4  # the deltas did turn
    state_clean = encode_state(E_cam, jaw).reshape(1001, 2, 10)
    state_biased = encode_state(B @ E_cam, jaw).reshape(1001, 2, 10)
    assert np.linalg.norm(state_biased[..., :3] - state_clean[..., :3], axis=-1).min() >= 0.001
    # replaying the biased actions from the biased start lands on the biased poses, B·E
    replay = integrate_actions(B @ E_cam[0], biased.reshape(1000, 14))
    assert np.abs(replay - B @ E_cam).max() <= 1e-9


# --- state ---------------------------------------------------------------------------------


def test_state_layout_and_round_trip(episode):
    _, _, jaw, E_cam = episode
    s = encode_state(E_cam[7], jaw[7])
    assert s.shape == (20,)
    R, p = E_cam[7, 1, :3, :3], E_cam[7, 1, :3, 3]
    np.testing.assert_array_equal(s[10:], [*p, R[0, 0], R[1, 0], R[2, 0], R[0, 1], R[1, 1], R[2, 1], jaw[7, 1]])
    states = encode_state(E_cam, jaw)
    assert states.shape == (1001, 20)
    E_back, jaw_back = decode_state(states)
    np.testing.assert_allclose(E_back, E_cam, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(jaw_back, jaw)


def test_decode_state_orthonormalises_a_predicted_6d_rotation():
    s = np.array([0.01, 0.02, 0.03, 2.0, 0.0, 0.0, 0.5, 3.0, 0.0, 0.4])  # columns (2,0,0), (0.5,3,0)
    E, jaw = decode_state(s)
    np.testing.assert_allclose(E[0], rigid(np.eye(3), [0.01, 0.02, 0.03]), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(jaw, [0.4])


def test_feature_names():
    assert action_names(2) == (
        *("psm1.dx", "psm1.dy", "psm1.dz", "psm1.droll", "psm1.dpitch", "psm1.dyaw", "psm1.jaw"),
        *("psm2.dx", "psm2.dy", "psm2.dz", "psm2.droll", "psm2.dpitch", "psm2.dyaw", "psm2.jaw"),
    )
    assert state_names(1) == tuple(
        f"psm1.{n}" for n in ("x", "y", "z", "r6d_0", "r6d_1", "r6d_2", "r6d_3", "r6d_4", "r6d_5", "jaw")
    )
    assert len(state_names(2)) == 20 and not any("/" in n for n in action_names(2) + state_names(2))


# --- bad input -----------------------------------------------------------------------------

EYE2 = np.broadcast_to(np.eye(4), (2, 4, 4))

BAD_INPUTS = [
    (
        lambda: matrix_from_euler_xyz(np.zeros((5, 2))),
        "matrix_from_euler_xyz: euler must have shape (..., 3), got (5, 2)",
    ),
    (
        lambda: euler_xyz_from_matrix(np.zeros((4, 4))),
        "euler_xyz_from_matrix: R must have shape (..., 3, 3), got (4, 4)",
    ),
    (
        lambda: encode_actions(np.eye(4), np.zeros((3, 4, 4)), np.zeros((3, 1))),
        "encode_actions: tool_world must have shape (T+1, n_arms, 4, 4), got (3, 4, 4)",
    ),
    (
        lambda: encode_actions(np.eye(4), np.zeros((1, 2, 4, 4)), np.zeros((1, 2))),
        "encode_actions: tool_world must have shape (T+1, n_arms, 4, 4) with T >= 1, got (1, 2, 4, 4)",
    ),
    (
        lambda: encode_actions(np.eye(4), np.zeros((3, 2, 4, 4)), np.zeros((3,))),
        "encode_actions: jaw must have shape (T+1, n_arms) = (3, 2), got (3,)",
    ),
    (
        lambda: encode_actions(np.zeros((2, 4, 4)), np.zeros((3, 2, 4, 4)), np.zeros((3, 2))),
        "encode_actions: cam2world_left must have shape (4, 4) or (T+1, 4, 4) = (3, 4, 4), got (2, 4, 4)",
    ),
    (
        lambda: decode_action(np.eye(4), np.zeros(7)),
        "decode_action: E_t_cam must have shape (n_arms, 4, 4), got (4, 4)",
    ),
    (lambda: decode_action(EYE2, np.zeros(7)), "decode_action: action must have shape (14,) for 2 arm(s), got (7,)"),
    (
        lambda: integrate_actions(EYE2, np.zeros((5, 7))),
        "integrate_actions: actions must have shape (T, 14) for 2 arm(s), got (5, 7)",
    ),
    (
        lambda: chunk_to_absolute(EYE2, np.zeros(14)),
        "chunk_to_absolute: chunk must have shape (k, 14) for 2 arm(s), got (14,)",
    ),
    (
        lambda: chunk_to_absolute(EYE2, np.zeros((3, 14)), "chunk"),
        "chunk_to_absolute: anchor must be one of ['step', 'chunk_start'], got 'chunk'",
    ),
    (
        lambda: absolute_to_chunk(EYE2, np.zeros((3, 1, 4, 4)), np.zeros((3, 1))),
        "absolute_to_chunk: poses must have shape (k, n_arms, 4, 4) with n_arms = 2, got (3, 1, 4, 4)",
    ),
    (
        lambda: absolute_to_chunk(EYE2, np.zeros((3, 2, 4, 4)), np.zeros((2, 2)), "chunk_start"),
        "absolute_to_chunk: jaws must have shape (k, n_arms) = (3, 2), got (2, 2)",
    ),
    (
        lambda: absolute_to_chunk(EYE2, np.zeros((3, 2, 4, 4)), np.zeros((3, 2)), "absolute"),
        "absolute_to_chunk: anchor must be one of ['step', 'chunk_start'], got 'absolute'",
    ),
    (lambda: encode_state(EYE2, np.zeros(3)), "encode_state: jaw must have shape (..., n_arms) = (2,), got (3,)"),
    (
        lambda: encode_state(np.eye(4), np.zeros(1)),
        "encode_state: E_cam must have shape (..., n_arms, 4, 4), got (4, 4)",
    ),
    (lambda: decode_state(np.zeros((4, 15))), "decode_state: state must have shape (..., 10 * n_arms), got (4, 15)"),
    (
        lambda: decode_state(np.array([0, 0, 0, 1, 0, 0, 2, 0, 0, 0.0])),
        "decode_state: the 6D rotation columns r6d_0..2 and r6d_3..5 must be non-zero and not parallel",
    ),
    (lambda: action_names(0), "action_names: n_arms must be an integer >= 1, got 0"),
    (
        lambda: state_names(1.5),  # type: ignore[arg-type]
        "state_names: n_arms must be an integer >= 1, got 1.5",
    ),
]


@pytest.mark.parametrize(
    ("call", "message"), BAD_INPUTS, ids=[m.split(":")[0] + str(i) for i, (_, m) in enumerate(BAD_INPUTS)]
)
def test_bad_inputs_name_the_shape(call, message):
    with pytest.raises(ValueError) as err:
        call()
    assert str(err.value) == message
