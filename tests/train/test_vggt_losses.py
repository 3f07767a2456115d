"""VGGT's losses on hand-computed numbers, its ground-truth normalisation on a hand-made pair, and
the pose encoding both ways (encode ∘ decode = identity)."""

from __future__ import annotations

import math

import pytest
import torch

from surgical3d.model.vggt import (
    extri_intri_to_pose_encoding,
    matrix_to_quaternion,
    pose_encoding_to_extri_intri,
    quaternion_to_matrix,
)
from surgical3d.train.vggt_losses import (
    TERM_NAMES,
    camera_loss,
    confidence_regression,
    gradient_term,
    loss_terms,
    term_counts,
    vggt_targets,
)

F64 = torch.float64


# --------------------------------------------------------------------------------------------
# pose encoding


def _random_pose_enc(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=F64)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, 3:] < 0, -q, q)  # the encoder's convention: q_w >= 0
    t = torch.randn(n, 3, generator=g, dtype=F64)
    fov = 0.3 + 2.0 * torch.rand(n, 2, generator=g, dtype=F64)  # radians in (0.3, 2.3)
    return torch.cat((t, q, fov), dim=-1)


def test_encoding_the_decoded_cameras_gives_the_encoding_back():
    pose = _random_pose_enc(500, 0).reshape(5, 100, 9)
    extrinsics, intrinsics = pose_encoding_to_extri_intri(pose, (42, 56))
    again = extri_intri_to_pose_encoding(extrinsics, intrinsics, (42, 56))
    assert torch.allclose(again, pose, atol=1e-12, rtol=0)


def test_decoding_the_encoded_cameras_gives_the_cameras_back():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(200, 4, generator=g, dtype=F64)
    R = quaternion_to_matrix(q)
    t = torch.randn(200, 3, 1, generator=g, dtype=F64)
    extrinsics = torch.cat((R, t), dim=-1)
    H, W = 392, 518
    fx, fy = 300 + 200 * torch.rand(200, generator=g, dtype=F64), 300 + 200 * torch.rand(200, generator=g, dtype=F64)
    K = torch.zeros(200, 3, 3, dtype=F64)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = fx, fy, W / 2, H / 2, 1.0
    e2, k2 = pose_encoding_to_extri_intri(extri_intri_to_pose_encoding(extrinsics, K, (H, W)), (H, W))
    assert torch.allclose(e2, extrinsics, atol=1e-12) and torch.allclose(k2, K, atol=1e-9)


@pytest.mark.parametrize(
    ("R", "q"),
    [
        # Half turns (the trace is -1: only the x, y or z reading is well conditioned).
        ([[1, 0, 0], [0, -1, 0], [0, 0, -1]], [1, 0, 0, 0]),
        ([[-1, 0, 0], [0, 1, 0], [0, 0, -1]], [0, 1, 0, 0]),
        ([[-1, 0, 0], [0, -1, 0], [0, 0, 1]], [0, 0, 1, 0]),
        # A quarter turn about z: q = (0, 0, sin 45°, cos 45°).
        ([[0, -1, 0], [1, 0, 0], [0, 0, 1]], [0, 0, math.sqrt(0.5), math.sqrt(0.5)]),
        ([[1, 0, 0], [0, 1, 0], [0, 0, 1]], [0, 0, 0, 1]),
    ],
)
def test_matrix_to_quaternion_on_hand_rotations(R, q):
    got = matrix_to_quaternion(torch.tensor(R, dtype=F64))
    assert torch.allclose(got, torch.tensor(q, dtype=F64), atol=1e-15)


def test_the_encoded_quaternion_has_a_non_negative_scalar_part():
    q = _random_pose_enc(300, 2)[:, 3:7]
    R = quaternion_to_matrix(-q)  # the same rotation from the opposite quaternion
    got = matrix_to_quaternion(R)
    assert bool((got[:, 3] >= 0).all()) and torch.allclose(got, q, atol=1e-12)


# --------------------------------------------------------------------------------------------
# the loss terms on hand numbers


def _depth_case():
    """A 2 x 2 depth map, one pixel invalid: residual [[0, 1], [2, 3]], confidence [[1, 2], [1, e]]."""
    pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=F64)[..., None]
    gt = torch.ones(2, 2, 1, dtype=F64)
    conf = torch.tensor([[1.0, 2.0], [1.0, math.e]], dtype=F64)
    mask = torch.tensor([[True, True], [True, False]])
    return pred, gt, conf, mask


def test_confidence_weighted_depth_term_by_hand():
    pred, gt, conf, mask = _depth_case()
    # Valid pixels: (0,0) |0|*1 - 0.2 log 1; (0,1) |1|*2 - 0.2 log 2; (1,0) |2|*1 - 0.2 log 1.
    want = (0.0 + (1 * 2 - 0.2 * math.log(2)) + 2 * 1) / 3
    assert float(confidence_regression(pred, gt, conf, mask, alpha=0.2)) == pytest.approx(want, rel=1e-12)
    # The optimum confidence of an error e is alpha / e (below 1 the expp1 activation cannot go).
    e = torch.tensor([[0.05]], dtype=F64)
    cs = torch.linspace(1.0, 8.0, 701, dtype=F64)
    values = [
        float(
            confidence_regression(
                e[..., None], torch.zeros(1, 1, 1, dtype=F64), c.reshape(1, 1), torch.ones(1, 1, dtype=torch.bool), 0.2
            )
        )
        for c in cs
    ]
    assert float(cs[int(torch.tensor(values).argmin())]) == pytest.approx(0.2 / 0.05, abs=0.01)


def test_gradient_term_by_hand():
    pred, gt, conf, mask = _depth_case()
    # Pairs with both pixels valid: (0,0)->(0,1): |1 - 0| * c(0,0) = 1; (0,0)->(1,0): |2 - 0| * 1 = 2.
    assert float(gradient_term(pred, gt, conf, mask, stride=1)) == pytest.approx((1 + 2) / 2, rel=1e-12)
    # Stride 2 leaves one pixel: no pair, the term is 0.
    assert float(gradient_term(pred, gt, conf, mask, stride=2)) == 0.0
    # Points: the norm of the difference of residual vectors, (3, 4, 0) - (0, 0, 0) -> 5, times c = 1.5.
    p = torch.tensor([[[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]]], dtype=F64)
    c = torch.tensor([[1.5, 9.0]], dtype=F64)
    assert float(gradient_term(p, torch.zeros_like(p), c, torch.ones(1, 2, dtype=torch.bool), 1)) == pytest.approx(7.5)


def test_camera_huber_by_hand():
    pred = torch.zeros(1, 1, 9, dtype=F64)
    gt = torch.zeros(1, 1, 9, dtype=F64)
    pred[0, 0, 0], pred[0, 0, 7] = 0.5, 2.0
    # Huber with delta 1: 0.5 e^2 below 1, |e| - 0.5 above; mean over the 9 numbers.
    assert float(camera_loss(pred, gt)) == pytest.approx((0.5 * 0.25 + (2.0 - 0.5)) / 9, rel=1e-12)


# --------------------------------------------------------------------------------------------
# ground truth normalisation


def _view(depth: float, pose_t: tuple[float, float, float], valid: list[list[bool]]) -> dict:
    K = torch.tensor([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]])
    d = torch.full((1, 2, 2), depth)
    v, u = torch.meshgrid(torch.arange(2.0), torch.arange(2.0), indexing="ij")
    pts = torch.stack(((u - 0.5) * depth / 2, (v - 0.5) * depth / 2, torch.full_like(u, depth)), dim=-1)[None]
    pose = torch.eye(4)[None].clone()
    pose[0, :3, 3] = torch.tensor(pose_t)
    return {
        "img": torch.zeros(1, 3, 2, 2),
        "depthmap": d,
        "pts3d": pts,
        "valid_mask": torch.tensor([valid]),
        "camera_pose": pose,
        "camera_intrinsics": K[None],
    }


def test_targets_are_in_the_first_camera_divided_by_the_mean_point_distance():
    v1 = _view(2.0, (0, 0, 0), [[True, True], [True, True]])
    v2 = _view(2.0, (0.1, 0, 0), [[True, False], [False, False]])
    t = vggt_targets(v1, v2)
    # Every point is at (±0.5, ±0.5, 2): distance sqrt(4.5) from camera 0, so s = sqrt(4.5).
    s = math.sqrt(4.5)
    assert float(t.scale[0]) == pytest.approx(s, rel=1e-6)
    assert torch.allclose(t.depth[0, 0, ..., 0], torch.full((2, 2), 2.0 / s))
    assert float(t.depth[0, 1, 0, 0, 0]) == pytest.approx(2.0 / s) and float(t.depth[0, 1, 1, 1, 0]) == 0.0
    fov = 2 * math.atan(1 / 2.0)  # (H/2) / f = 1 / 2 for the 2 x 2 image
    want = torch.tensor([[[0, 0, 0, 0, 0, 0, 1, fov, fov], [-0.1 / s, 0, 0, 0, 0, 0, 1, fov, fov]]])
    assert torch.allclose(t.pose_enc, want.float(), atol=1e-7)  # camera 1 from camera 0: t = -C / s
    assert term_counts(t) == [18, 5, 4, 0, 0, 5, 4, 0, 0]  # 4 + 1 pixels; 4 pairs in frame 0, none in frame 1
    # A pair without any valid pixel keeps scale 1 (no division by zero).
    empty = vggt_targets(_view(2.0, (0, 0, 0), [[False] * 2] * 2), _view(2.0, (0.1, 0, 0), [[False] * 2] * 2))
    assert float(empty.scale[0]) == 1.0 and torch.isfinite(empty.pose_enc).all()


def test_loss_terms_are_zero_for_a_perfect_prediction_at_confidence_one():
    v1 = _view(2.0, (0, 0, 0), [[True, True], [True, True]])
    v2 = _view(2.0, (0.1, 0, 0), [[True, True], [True, False]])
    t = vggt_targets(v1, v2)
    ones = torch.ones(1, 2, 2, 2)
    pred = {
        "pose_enc": t.pose_enc.clone(),
        "depth": t.depth.clone(),
        "depth_conf": ones,
        "world_points": t.points.clone(),
        "world_points_conf": ones,
    }
    terms = loss_terms(pred, t, alpha=0.2)
    assert len(terms) == len(TERM_NAMES) and all(float(x) == pytest.approx(0.0, abs=1e-7) for x in terms)
    pred["depth"] = pred["depth"] + 0.25  # a constant depth error: no gradient term, |0.25| * 1 per pixel
    terms = dict(zip(TERM_NAMES, loss_terms(pred, t, alpha=0.2), strict=True))
    assert float(terms["depth"]) == pytest.approx(0.25) and float(terms["depth_grad_1"]) == pytest.approx(0.0, abs=1e-7)
