"""PSM-like arm kinematics (surgical3d/demos/kinematics.py): the FK convention checked against
build_tool's mesh and hold_in_jaws, the closed-form IK round trips, the RCM invariant, the arm
through a composed tool pose, unreachable targets and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surgical3d.assets.instruments import TOOLS, build_tool, gen_suture_needle, hold_in_jaws
from surgical3d.demos import kinematics as K

ALBEDO = (0.08, 0.08, 0.08)


def _apply(T: np.ndarray, v: np.ndarray) -> np.ndarray:
    return v @ T[:3, :3].T + T[:3, 3]


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(R))
    return Q if np.linalg.det(Q) > 0 else -Q


def _composer_pose(direction: np.ndarray, tip: np.ndarray, spin: float) -> np.ndarray:
    """object2world the way the composer poses a tool: +z along the shaft direction, a spin about
    it, the origin at the tip (synth/sampling.py ``_frame_z_to``)."""
    z = direction / np.linalg.norm(direction)
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(spin), math.sin(spin)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, tip
    return T


def _arm(tool: str = "large_needle_driver", scale: float = 1.0, seed: int = 0, **limits):
    rng = np.random.default_rng(seed)
    d = np.array([math.cos(1.1), math.sin(1.1), 0.6])
    return K.arm_through(tool, scale, _composer_pose(d, rng.uniform(-0.03, 0.03, 3), 0.7), 0.12, **limits)


def _jaws(parts) -> np.ndarray:
    return np.concatenate([p.vertices for p in parts if p.name in ("jaw_upper", "jaw_lower")])


@pytest.mark.parametrize("scale", [1.0, 1.3])
@pytest.mark.parametrize("tool", list(TOOLS))
def test_fk_agrees_with_the_articulated_mesh(tool, scale):
    rng = np.random.default_rng(7)
    straight = _jaws(build_tool(tool, scale, ALBEDO, 0.5, 0.0, 0.0, 0.0))
    arm, q0 = _arm(tool, scale)
    for _ in range(3):
        pitch_deg, yaw_deg = rng.uniform(-60, 60, 2)
        bent = _jaws(build_tool(tool, scale, ALBEDO, 0.5, 0.0, pitch_deg, yaw_deg))
        pitch, yaw = math.radians(pitch_deg), math.radians(yaw_deg)
        np.testing.assert_allclose(bent, _apply(K.tool_to_ee(arm, pitch, yaw), straight), rtol=0, atol=1e-12)
        # In the world: the bent mesh placed by ^W T_O is the straight jaws placed by ^W T_E.
        q = q0 + np.r_[rng.uniform(-0.5, 0.5, 2), 0.01, rng.uniform(-2, 2), 0.0, 0.0, 0.0]
        q[4:6] = pitch, yaw
        np.testing.assert_allclose(_apply(K.fk_tool(arm, q), bent), _apply(K.fk(arm, q), straight), rtol=0, atol=1e-12)


def test_straight_wrist_puts_e_on_o():
    arm, _ = _arm()
    np.testing.assert_array_equal(K.tool_to_ee(arm, 0.0, 0.0), np.eye(4))


@pytest.mark.parametrize("tool", ["large_needle_driver", "maryland_dissector"])
def test_grasp_point_is_where_hold_in_jaws_grips(tool):
    rng = np.random.default_rng(3)
    scale = 1.2
    arm, q0 = _arm(tool, scale)
    needle = gen_suture_needle(rng, scale, ALBEDO, 0.3)[0]
    # The gripped point: on the wire's centreline a third of the way along the half circle from
    # the swage end (gen_suture_needle's arc: centre (R cos a, R sin a − R/2, wire/2)).
    R_n = needle.meta["arc_length_m"] / math.pi
    a = math.pi / 3
    grip_n = np.array([R_n * math.cos(a), R_n * math.sin(a) - R_n / 2, needle.meta["wire_diameter_m"] / 2])
    for pitch_deg, yaw_deg in ((0.0, 0.0), (35.0, -20.0), (-50.0, 45.0)):
        meta = build_tool(tool, scale, ALBEDO, 0.5, 20.0, pitch_deg, yaw_deg)[0].meta
        held = hold_in_jaws(needle, meta, scale)
        # hold_in_jaws moves the needle rigidly: recover that map from the vertices.
        A = np.c_[needle.vertices, np.ones(len(needle.vertices))]
        M, *_ = np.linalg.lstsq(A, held.vertices, rcond=None)
        grip_o = np.r_[grip_n, 1.0] @ M
        T_OE = K.tool_to_ee(arm, math.radians(pitch_deg), math.radians(yaw_deg))
        np.testing.assert_allclose(grip_o, _apply(T_OE, K.grasp_point_E(arm)), rtol=0, atol=1e-10)
        q = q0.copy()
        q[4:6] = math.radians(pitch_deg), math.radians(yaw_deg)
        np.testing.assert_allclose(
            _apply(K.fk_tool(arm, q), grip_o), _apply(K.fk(arm, q), K.grasp_point_E(arm)), rtol=0, atol=1e-10
        )


def test_ik_inverts_fk_on_random_joints_within_limits():
    rng = np.random.default_rng(11)
    for tool in TOOLS:
        arm, q0 = _arm(tool, 1.0 + 0.1 * list(TOOLS).index(tool))
        lim = K.joint_limits(arm)
        for _ in range(50):
            q = rng.uniform(lim[0], lim[1])
            T = K.fk(arm, q)
            res = K.ik(arm, T, q0)
            assert res.converged and res.pos_err_m <= 1e-9 and res.rot_err_rad <= 1e-9
            np.testing.assert_allclose(res.q[:6], q[:6], rtol=0, atol=1e-9)
            assert res.q[6] == q0[6]  # the jaw comes from q_init
            np.testing.assert_allclose(K.fk(arm, res.q), T, rtol=0, atol=1e-9)
            assert K.within_limits(arm, res.q)


def test_ik_reaches_independently_drawn_poses():
    # Targets that are not FK outputs: random orientations at random points below the RCM. Those
    # reported reached are reached (FK(IK(T)) = T), and most inside the workspace are.
    rng = np.random.default_rng(5)
    arm, q0 = _arm()
    reached = 0
    for _ in range(100):
        T = np.eye(4)
        T[:3, :3] = _random_rotation(rng)
        depth = rng.uniform(0.06, 0.2)
        T[:3, 3] = arm.rcm - depth * (arm.R_rcm @ np.r_[rng.uniform(-0.3, 0.3, 2), 1.0])
        res = K.ik(arm, T, q0)
        assert K.within_limits(arm, res.q)
        if res.converged:
            reached += 1
            np.testing.assert_allclose(K.fk(arm, res.q), T, rtol=0, atol=1e-9)
    assert reached >= 30


def test_rcm_invariant_for_any_joints():
    rng = np.random.default_rng(2)
    arm, _ = _arm(scale=1.3)
    for _ in range(300):
        q = rng.uniform(-3, 3, 7) * [1, 1, 0.05, 2, 1, 1, 1] + [0, 0, 0.1, 0, 0, 0, 0]
        assert K.shaft_distance_to_rcm(arm, q) <= 1e-12
    # The distance is a real distance: a shaft line moved 1 mm sideways off the RCM measures 1 mm.
    off = K.ArmGeometry(arm.tool, arm.scale, arm.rcm + 0.001 * arm.R_rcm[:, 0], arm.R_rcm)
    T = K.fk_tool(off, np.r_[0.0, 0.0, 0.1, 0.4, 0.0, 0.0, 0.0])
    line = arm.rcm - T[:3, 3]
    assert math.isclose(np.linalg.norm(line - np.dot(line, T[:3, 2]) * T[:3, 2]), 0.001, abs_tol=1e-15)


def test_jacobian_is_the_derivative_of_fk():
    rng = np.random.default_rng(9)
    arm, _ = _arm("maryland_dissector", 1.1)
    lim = K.joint_limits(arm)
    h = 1e-6
    for _ in range(5):
        q = rng.uniform(lim[0], lim[1])
        J = K.jacobian(arm, q)
        for j in range(6):
            dq = np.zeros(7)
            dq[j] = h
            Tp, Tm = K.fk(arm, q + dq), K.fk(arm, q - dq)
            np.testing.assert_allclose(J[:3, j], (Tp[:3, 3] - Tm[:3, 3]) / (2 * h), rtol=0, atol=1e-8)
            w = K.rotation_log(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
            np.testing.assert_allclose(J[3:, j], w, rtol=0, atol=1e-8)


def test_rotation_log_angles():
    for angle in (0.0, 1e-9, 0.3, 2.0, math.pi - 1e-9, math.pi):
        axis = np.array([2.0, -1.0, 0.5]) / math.sqrt(5.25)
        K_ = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + math.sin(angle) * K_ + (1 - math.cos(angle)) * K_ @ K_
        np.testing.assert_allclose(K.rotation_log(R), axis * angle, rtol=0, atol=1e-8)


@pytest.mark.parametrize("tool", list(TOOLS))
def test_arm_through_reproduces_the_composed_pose(tool):
    rng = np.random.default_rng(4)
    scale = 1.15
    for _ in range(5):
        theta, lift, spin = rng.uniform(0, 2 * math.pi), rng.uniform(0.25, 0.9), rng.uniform(0, 2 * math.pi)
        direction = np.array([math.cos(theta), math.sin(theta), lift])
        T = _composer_pose(direction, rng.uniform(-0.05, 0.05, 3), spin)
        d = rng.uniform(0.05, 0.2)
        arm, q0 = K.arm_through(tool, scale, T, d)
        np.testing.assert_array_equal(q0, [0.0, 0.0, d, 0.0, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(K.fk_tool(arm, q0), T, rtol=0, atol=1e-12)
        np.testing.assert_allclose(K.fk(arm, q0), T, rtol=0, atol=1e-12)
        # The RCM lies on the shaft mesh's axis, d from the tip along the composer's direction.
        np.testing.assert_allclose(arm.rcm, T[:3, 3] + d * direction / np.linalg.norm(direction), atol=1e-15)
        shaft = build_tool(tool, scale, ALBEDO, 0.5, 0.0, 0.0, 0.0)[0].vertices
        assert shaft[:, 2].min() < d < shaft[:, 2].max()
        axis_w = _apply(T, np.array([[0.0, 0.0, d]]))[0]
        np.testing.assert_allclose(axis_w, arm.rcm, rtol=0, atol=1e-15)
        # IK from elsewhere finds q0 again.
        res = K.ik(arm, T, q0 + np.array([0.2, -0.1, 0.01, 0.5, 0.3, -0.2, 0.0]))
        assert res.converged
        np.testing.assert_allclose(res.q, q0, rtol=0, atol=1e-9)


def _unreachable_case(arm, q0, q_bad):
    T = K.fk(arm, q_bad)
    res = K.ik(arm, T, q0)
    assert not res.converged
    assert K.within_limits(arm, res.q)
    # What gets recorded is the achieved pose, and the reported errors are its errors.
    achieved = K.fk(arm, res.q)
    assert math.isclose(res.pos_err_m, float(np.linalg.norm(achieved[:3, 3] - T[:3, 3])), rel_tol=1e-12)
    assert math.isclose(
        res.rot_err_rad, float(np.linalg.norm(K.rotation_log(T[:3, :3] @ achieved[:3, :3].T))), rel_tol=1e-9
    )
    # Refinement does no worse than clipping the exact (out-of-limit) solution.
    clipped = K.fk(arm, K.clamp(arm, q_bad))
    w = K.POS_WEIGHT_M
    cost = (res.pos_err_m / w) ** 2 + res.rot_err_rad**2
    e_c = np.linalg.norm(clipped[:3, 3] - T[:3, 3]) / w, np.linalg.norm(K.rotation_log(T[:3, :3] @ clipped[:3, :3].T))
    assert cost <= e_c[0] ** 2 + e_c[1] ** 2 + 1e-15
    return res


def test_unreachable_targets_are_clipped_and_reported():
    arm, q0 = _arm()
    lo, hi = arm.insertion_range_m
    res = _unreachable_case(arm, q0, np.array([0.2, -0.1, hi + 0.02, 0.4, 0.1, 0.2, 0.0]))
    assert res.q[2] == hi and res.pos_err_m > 0.005
    res = _unreachable_case(arm, q0, np.array([0.2, -0.1, lo - 0.005, 0.4, 0.1, 0.2, 0.0]))
    assert res.q[2] == lo
    res = _unreachable_case(arm, q0, np.array([0.1, 0.2, 0.1, 0.3, math.radians(88), 0.2, 0.0]))
    assert res.q[4] == arm.wrist_limit_rad
    _unreachable_case(arm, q0, np.array([0.1, 0.2, 0.1, 0.3, 0.2, math.radians(-86), 0.0]))
    _unreachable_case(arm, q0, np.array([math.radians(85), 0.2, 0.1, 0.3, 0.2, 0.1, 0.0]))
    # On the limit itself the target is reached.
    q = np.array([0.1, 0.2, hi, 0.3, arm.wrist_limit_rad, -arm.wrist_limit_rad, 0.0])
    res = K.ik(arm, K.fk(arm, q), q0)
    assert res.converged and K.within_limits(arm, res.q)
    np.testing.assert_allclose(res.q, q * [1, 1, 1, 1, 1, 1, 0], rtol=0, atol=1e-9)


def test_clamp_and_within_limits():
    arm, _ = _arm(max_jaw_rad=0.5, wrist_limit_rad=1.0, pan_tilt_limit_rad=0.8, insertion_range_m=(0.05, 0.2))
    q = np.array([-2.0, 2.0, 0.3, 4.0, -1.5, 1.2, 0.7])
    np.testing.assert_array_equal(K.clamp(arm, q), [-0.8, 0.8, 0.2, math.pi, -1.0, 1.0, 0.5])
    assert not K.within_limits(arm, q)
    assert K.within_limits(arm, K.clamp(arm, q))
    assert not K.within_limits(arm, [0, 0, 0.1, 0, 0, 0, -0.01])
    assert K.within_limits(arm, [0.8, -0.8, 0.05, -math.pi, 1.0, -1.0, 0.0])
    default, _ = _arm("curved_scissors")
    assert default.max_jaw_rad == math.radians(45.0)
    assert default.wrist_limit_rad == math.radians(80.0) and default.pan_tilt_limit_rad == math.radians(75.0)


def test_unknown_tool():
    with pytest.raises(ValueError) as err:
        _arm("scalpel")
    assert str(err.value) == (
        "unknown tool 'scalpel': known tools are cadiere_forceps, large_needle_driver, "
        "maryland_dissector, curved_scissors"
    )


def test_bad_shapes_and_values():
    arm, q0 = _arm()
    for fn in (K.fk, K.fk_tool, K.clamp, K.within_limits, K.shaft_distance_to_rcm, K.jacobian):
        with pytest.raises(ValueError) as err:
            fn(arm, np.zeros(6))
        assert str(err.value) == (
            "q must have shape (7,) (pan, tilt, insertion, roll, wrist_pitch, wrist_yaw, jaw), got (6,)"
        )
    with pytest.raises(ValueError, match=r"^q must have shape \(7,\) .*, got \(1, 7\)$"):
        K.ik(arm, np.eye(4), q0[None])
    with pytest.raises(ValueError) as err:
        K.ik(arm, np.eye(3), q0)
    assert str(err.value) == "T_target must have shape (4, 4), got (3, 3)"
    with pytest.raises(ValueError) as err:
        K.arm_through("cadiere_forceps", 1.0, np.eye(4)[:3], 0.1)
    assert str(err.value) == "object2world must have shape (4, 4), got (3, 4)"
    with pytest.raises(ValueError) as err:
        K.arm_through("cadiere_forceps", 1.0, np.eye(4), 0.28)
    assert str(err.value) == "rcm_distance_m = 0.28: must be in the insertion range [0.03, 0.25] m"
    with pytest.raises(ValueError) as err:
        K.arm_through("maryland_dissector", 1.0, np.eye(4), 0.1, insertion_range_m=(0.02, 0.25))
    assert str(err.value) == (
        "insertion_range_m = (0.02, 0.25): the low end must exceed the wrist's pitch pivot height "
        "0.0202 m (the wrist must be past the RCM)"
    )
    with pytest.raises(ValueError) as err:
        K.arm_through("cadiere_forceps", 1.0, np.eye(4), 0.1, insertion_range_m=(0.03, 0.3))
    assert str(err.value) == "insertion_range_m = (0.03, 0.3): must be low < high <= 0.2716 m (the tool's length)"
    with pytest.raises(ValueError) as err:
        K.arm_through("cadiere_forceps", 1.0, np.eye(4), 0.1, wrist_limit_rad=2.0)
    assert str(err.value) == "wrist_limit_rad = 2.0: must be in (0, 1.5708)"
    with pytest.raises(ValueError) as err:
        K.arm_through("large_needle_driver", 1.0, np.eye(4), 0.1, max_jaw_rad=1.0)
    assert str(err.value) == "max_jaw_rad = 1.0: must be in [0, 0.698132] for large_needle_driver"
    with pytest.raises(ValueError) as err:
        K.arm_through("cadiere_forceps", 0.0, np.eye(4), 0.1)
    assert str(err.value) == "scale = 0.0: must be a positive number"
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError) as err:
        K.arm_through("cadiere_forceps", 1.0, mirrored, 0.1)
    assert str(err.value) == "R_rcm must be a rotation (orthonormal, determinant +1)"
    with pytest.raises(ValueError) as err:
        K.ArmGeometry("cadiere_forceps", 1.0, np.zeros(2), np.eye(3))
    assert str(err.value) == "rcm must be a finite (3,) point, got shape (2,)"
    with pytest.raises(ValueError) as err:
        K.ArmGeometry("cadiere_forceps", 1.0, np.zeros(3), np.eye(4))
    assert str(err.value) == "R_rcm must have shape (3, 3), got (4, 4)"
