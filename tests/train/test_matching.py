"""MASt3R's matching loss: correspondences against the analytic disparity of a plane seen by a
rectified pair, occlusion, InfoNCE 'proper' against a numpy computation written from the formula,
and the confidence weighting."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from surgical3d.data.geometry import pointmap
from surgical3d.train.matching import (
    CONF_ALPHA,
    ConfMatchingLoss,
    correspondences,
    info_nce_proper,
    match_counts,
)

H, W, F, B_M, Z = 12, 20, 100.0, 0.004, 0.1  # disparity F B / Z = 4 px


def _K():
    return np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def _views(right_depth: np.ndarray | None = None):
    """A fronto-parallel plane at Z in front of a rectified pair, the right eye B_M along +x, as
    surgical3d.data.views builds training views (view 2's pts3d in view 1's frame)."""
    K = _K()
    pose = np.eye(4)
    pose[0, 3] = B_M  # view 2's camera -> view 1's frame
    d1 = np.full((H, W), Z)
    d2 = np.full((H, W), Z) if right_depth is None else right_depth

    def view(depth, T):
        return {
            "pts3d": torch.from_numpy(pointmap(depth, K, T)[None]),
            "depthmap": torch.from_numpy(depth[None]),
            "valid_mask": torch.from_numpy(depth[None] > 0),
            "camera_intrinsics": torch.from_numpy(K[None]),
            "camera_pose": torch.from_numpy(T[None]),
        }

    return view(d1, np.eye(4)), view(d2, pose)


def test_correspondences_follow_the_plane_s_disparity_and_skip_what_falls_outside():
    v1, v2 = _views()
    i1, i2, ok = correspondences(v1, v2, H * W)
    k = int(ok.sum())
    # Pixel (u, v) of the left eye sees the point the right eye sees at (u - 4, v): the columns
    # u < 4 fall outside the right image.
    assert k == H * (W - 4) == match_counts(v1, v2, H * W)[0]
    u1, u2 = i1[0, :k] % W, i2[0, :k] % W
    assert (u1 - u2 == 4).all() and (i1[0, :k] // W == i2[0, :k] // W).all()
    assert not ok[0, k:].any()
    # At most n are drawn, all distinct.
    i1, _, ok = correspondences(v1, v2, 50)
    assert int(ok.sum()) == 50 and len(set(i1[0].tolist())) == 50


def test_points_the_right_eye_sees_nearer_are_occluded_and_do_not_match():
    d2 = np.full((H, W), Z)
    d2[:, 8:12] = 0.05  # something nearer in front of right-eye columns 8-11
    v1, v2 = _views(d2)
    _, i2, ok = correspondences(v1, v2, H * W)
    k = int(ok.sum())
    assert k == H * (W - 4 - 4)
    assert not ((i2[0, :k] % W >= 8) & (i2[0, :k] % W < 12)).any()


def test_info_nce_proper_matches_the_formula_computed_in_numpy():
    rng = np.random.default_rng(0)
    d1, d2 = rng.normal(size=(2, 7, 5))
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    tau = 0.05
    want = []
    for i in range(7):
        s = [[float(d1[a] @ d2[b]) / tau for b in range(7)] for a in range(7)]
        col = math.exp(s[i][i]) / sum(math.exp(s[k][i]) for k in range(7))
        row = math.exp(s[i][i]) / sum(math.exp(s[i][k]) for k in range(7))
        want.append(-math.log(col) - math.log(row))
    got = info_nce_proper(torch.from_numpy(d1), torch.from_numpy(d2), tau)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-9)


def test_conf_matching_loss_is_the_confidence_weighted_infonce_and_trains_both_heads():
    v1, v2 = _views()
    n = H * (W - 4)
    # Descriptors one-hot per column (so matches are identical, everything else orthogonal
    # except the same column in other rows), confidence exp(0) = 1 and exp(0.5).
    cols = torch.arange(H * W) % W
    desc1 = torch.nn.functional.one_hot(cols, W).double().reshape(1, H, W, W).requires_grad_()
    desc2 = torch.nn.functional.one_hot((cols + 4) % W, W).double().reshape(1, H, W, W).requires_grad_()
    conf1 = torch.ones(1, H, W, dtype=torch.float64, requires_grad=True)
    conf2 = torch.full((1, H, W), math.exp(0.5), dtype=torch.float64)
    loss = ConfMatchingLoss(n)(v1, v2, {"desc": desc1, "desc_conf": conf1}, {"desc": desc2, "desc_conf": conf2})
    # Each match has H - 1 equally similar rivals (same column, other rows: S = 1 / tau) in its
    # row and its column and n - H orthogonal ones: l = 2 log(H + (n - H) e^(-1 / tau)).
    ell = 2 * math.log(H + (n - H) * math.exp(-1 / 0.05))
    C = (1 + math.exp(0.5)) / 2
    assert loss.item() == pytest.approx(ell * C - CONF_ALPHA * math.log(C), rel=1e-6)
    loss.backward()
    assert desc1.grad is not None and conf1.grad is not None and float(conf1.grad.abs().sum()) > 0


def test_a_pair_without_correspondences_gives_a_zero_that_keeps_the_graph():
    v1, v2 = _views()
    v2["camera_pose"][0, 0, 3] = 10.0  # the right eye 10 m away: nothing lands in it
    assert match_counts(v1, v2, 8) == [0]
    desc = torch.zeros(1, H, W, 4, requires_grad=True)
    conf = torch.ones(1, H, W)
    loss = ConfMatchingLoss(8)(v1, v2, {"desc": desc, "desc_conf": conf}, {"desc": desc, "desc_conf": conf})
    assert loss.item() == 0.0 and loss.requires_grad
