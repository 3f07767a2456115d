"""The scale-invariant log-depth term: zero for any scale of the truth, the analytic value for a
known log offset on a minority of pixels, and ConfLoss itself at weight 0."""

from __future__ import annotations

import math

import pytest
import torch

from surgical3d.train.depth_term import WithDepthTerm, log_depth_shape_error
from surgical3d.train.losses import ConfLoss, Regr3D


def _gt(B=2, H=6, W=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return 0.03 + 0.1 * torch.rand(B, H, W, generator=g)


def test_any_global_scale_of_the_truth_has_zero_error():
    gt = _gt()
    mask = torch.ones_like(gt, dtype=torch.bool)
    for scale in (1e-3, 1.0, 7.5):
        assert float(log_depth_shape_error(gt * scale, gt, mask)) == pytest.approx(0.0, abs=1e-6)


def test_a_log_offset_on_a_minority_of_pixels_costs_its_share():
    gt = _gt(B=1)
    pred = gt * 2.0
    off = torch.zeros_like(gt, dtype=torch.bool)
    off[0, :2] = True  # 16 of 48 pixels: the median log ratio stays log 2
    pred[off] = pred[off] * math.exp(0.3)
    mask = torch.ones_like(gt, dtype=torch.bool)
    assert float(log_depth_shape_error(pred, gt, mask)) == pytest.approx(0.3 * 16 / 48, rel=1e-5)
    # Pixels outside the mask, and non-positive predictions, are left out.
    pred[0, 5, 0] = -1.0
    mask[0, 4] = False
    expect = 0.3 * 16 / (48 - 8 - 1)
    assert float(log_depth_shape_error(pred, gt, mask)) == pytest.approx(expect, rel=1e-5)


def _views(B=2, H=6, W=8):
    gt = []
    for k in range(2):
        z = _gt(B, H, W, seed=k)
        pts = torch.stack([torch.zeros_like(z) + 0.01 * k, torch.zeros_like(z), z], dim=-1)
        gt.append({"pts3d": pts, "valid_mask": torch.ones(B, H, W, dtype=torch.bool)})
    g = torch.Generator().manual_seed(5)
    p1 = {"pts3d": torch.rand(B, H, W, 3, generator=g) + 0.1, "conf": 1 + torch.rand(B, H, W, generator=g)}
    p2 = {
        "pts3d_in_other_view": torch.rand(B, H, W, 3, generator=g) + 0.1,
        "conf": 1 + torch.rand(B, H, W, generator=g),
    }
    return gt[0], gt[1], p1, p2


def test_weight_zero_is_conf_loss_and_the_term_adds_weight_times_both_views():
    conf = ConfLoss(Regr3D(norm_mode="avg_dis"), alpha=0.2)
    g1, g2, p1, p2 = _views()
    base, _ = conf(g1, g2, p1, p2)
    assert torch.equal(WithDepthTerm(conf, 0.0)(g1, g2, p1, p2)[0], base)
    total, details = WithDepthTerm(conf, 0.5)(g1, g2, p1, p2)
    d1 = log_depth_shape_error(p1["pts3d"][..., 2], g1["pts3d"][..., 2], g1["valid_mask"])
    d2 = log_depth_shape_error(p2["pts3d_in_other_view"][..., 2], g2["pts3d"][..., 2], g2["valid_mask"])
    torch.testing.assert_close(total, base + 0.5 * (d1 + d2))
    assert set(details) >= {"depth_term_1", "depth_term_2", "conf_loss_1"}
    with pytest.raises(ValueError, match="weight must be >= 0"):
        WithDepthTerm(conf, -1.0)
