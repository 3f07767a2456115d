"""Regr3D / ConfLoss against values computed by hand (numpy loops) on 2x2 point maps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from surgical3d.train.losses import (
    ConfLoss,
    Regr3D,
    average_distance,
    l21,
    normalize_pair,
    regr3d_pixel_losses,
)

ALPHA = 0.2


def make_pair(seed: int = 0, batch: int = 2) -> dict[str, np.ndarray]:
    """Random 2x2 GT and predicted point maps for both views, with some invalid pixels."""
    rng = np.random.default_rng(seed)
    data = {
        "gt1": rng.uniform(-1, 1, (batch, 2, 2, 3)) + np.array([0, 0, 3]),
        "gt2": rng.uniform(-1, 1, (batch, 2, 2, 3)) + np.array([0.1, 0, 3]),
        "pred1": rng.uniform(-1, 1, (batch, 2, 2, 3)) + np.array([0, 0, 2]),
        "pred2": rng.uniform(-1, 1, (batch, 2, 2, 3)) + np.array([0, 0, 2]),
        "conf1": rng.uniform(1.1, 4, (batch, 2, 2)),
        "conf2": rng.uniform(1.1, 4, (batch, 2, 2)),
        "valid1": np.ones((batch, 2, 2), bool),
        "valid2": np.ones((batch, 2, 2), bool),
    }
    data["valid1"][0, 0, 1] = False
    data["valid2"][0, 1, 1] = False
    data["valid2"][1, 0, 0] = False
    return data


def scale_by_hand(p1: np.ndarray, p2: np.ndarray, v1: np.ndarray, v2: np.ndarray) -> float:
    """avg_dis of one sample: sum of |p| over valid pixels of both views / their count."""
    total, count = 0.0, 0
    for pts, valid in ((p1, v1), (p2, v2)):
        for i in range(2):
            for j in range(2):
                if valid[i, j]:
                    total += math.sqrt(sum(float(c) ** 2 for c in pts[i, j]))
                    count += 1
    return total / (count + 1e-8)


def pixel_losses_by_hand(
    d: dict[str, np.ndarray], metric: list[bool] | None = None, gt_scale: bool = False
) -> tuple[list[float], list[float], list[float], list[float]]:
    """Per-valid-pixel L21 losses and confidences of both views, pooled over the batch."""
    l1, l2, c1, c2 = [], [], [], []
    for b in range(d["gt1"].shape[0]):
        s_gt = scale_by_hand(d["gt1"][b], d["gt2"][b], d["valid1"][b], d["valid2"][b])
        s_pr = scale_by_hand(d["pred1"][b], d["pred2"][b], d["valid1"][b], d["valid2"][b])
        g = 1.0 if gt_scale else s_gt
        p = g if (metric is not None and metric[b]) else s_pr
        for view, losses, confs in ((1, l1, c1), (2, l2, c2)):
            for i in range(2):
                for j in range(2):
                    if d[f"valid{view}"][b, i, j]:
                        diff = d[f"pred{view}"][b, i, j] / p - d[f"gt{view}"][b, i, j] / g
                        losses.append(math.sqrt(sum(float(x) ** 2 for x in diff)))
                        confs.append(float(d[f"conf{view}"][b, i, j]))
    return l1, l2, c1, c2


def as_dicts(d: dict[str, np.ndarray], **gt_extra: torch.Tensor) -> tuple[dict, dict, dict, dict]:
    t = {k: torch.from_numpy(v) for k, v in d.items()}
    gt1 = {"pts3d": t["gt1"], "valid_mask": t["valid1"], **gt_extra}
    gt2 = {"pts3d": t["gt2"], "valid_mask": t["valid2"]}
    pred1 = {"pts3d": t["pred1"].requires_grad_(), "conf": t["conf1"]}
    pred2 = {"pts3d_in_other_view": t["pred2"].requires_grad_(), "conf": t["conf2"]}
    return gt1, gt2, pred1, pred2


def test_l21_is_euclidean_distance() -> None:
    a = torch.tensor([[3.0, 4.0, 0.0], [1.0, 1.0, 1.0]])
    assert l21(a, torch.zeros(2, 3)).tolist() == pytest.approx([5.0, math.sqrt(3)])


def test_average_distance_is_joint_over_both_views() -> None:
    d = make_pair()
    got = average_distance(*(torch.from_numpy(d[k]) for k in ("gt1", "gt2", "valid1", "valid2")))
    expected = [scale_by_hand(d["gt1"][b], d["gt2"][b], d["valid1"][b], d["valid2"][b]) for b in range(2)]
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


def test_average_distance_by_hand_on_a_tiny_example() -> None:
    p1 = torch.tensor([[[[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]], [[1.0, 0, 0], [9.0, 9, 9]]]])
    p2 = torch.tensor([[[[0.0, 6.0, 8.0], [0.0, 0.0, 1.0]], [[0.0, 2, 0], [0.0, 0, 4]]]])
    v1 = torch.tensor([[[True, True], [True, False]]])  # the 9,9,9 outlier is invalid
    v2 = torch.tensor([[[True, False], [False, False]]])
    # (5 + 2 + 1 + 10) / 4
    assert average_distance(p1, p2, v1, v2).item() == pytest.approx(4.5)


def test_regr3d_avg_dis_matches_hand_values() -> None:
    d = make_pair()
    l1, l2, _, _ = pixel_losses_by_hand(d)
    loss, details = Regr3D(l21, norm_mode="avg_dis")(*as_dicts(d))
    assert loss.item() == pytest.approx(np.mean(l1) + np.mean(l2), rel=1e-10)
    assert details["Regr3D_pts3d_1"].item() == pytest.approx(np.mean(l1), rel=1e-10)


def test_conf_loss_matches_hand_values() -> None:
    d = make_pair(seed=3)
    l1, l2, c1, c2 = pixel_losses_by_hand(d)
    expected = sum(
        np.mean([li * ci - ALPHA * math.log(ci) for li, ci in zip(ls, cs, strict=True)])
        for ls, cs in ((l1, c1), (l2, c2))
    )
    criterion = ConfLoss(Regr3D(l21, norm_mode="avg_dis"), alpha=ALPHA)
    loss, details = criterion(*as_dicts(d))
    assert loss.item() == pytest.approx(expected, rel=1e-10)
    assert set(details) == {"conf_loss_1", "conf_loss_2", "Regr3D_pts3d_1", "Regr3D_pts3d_2"}
    loss.backward()


def test_scale_invariance_of_avg_dis() -> None:
    d = make_pair()
    d["pred1"], d["pred2"] = 3.7 * d["gt1"], 3.7 * d["gt2"]
    loss, _ = Regr3D(l21, norm_mode="avg_dis")(*as_dicts(d))
    assert loss.item() == pytest.approx(0.0, abs=1e-12)


def test_metric_samples_use_the_gt_scale_for_the_prediction() -> None:
    d = make_pair(seed=5)
    metric = torch.tensor([True, False])
    l1, l2, _, _ = pixel_losses_by_hand(d, metric=[True, False])
    loss, _ = Regr3D(l21, norm_mode="?avg_dis")(*as_dicts(d, is_metric_scale=metric))
    assert loss.item() == pytest.approx(np.mean(l1) + np.mean(l2), rel=1e-10)
    # A prediction 3.7x too large: free for the non-metric sample, penalised for the metric one.
    d["pred1"], d["pred2"] = 3.7 * d["gt1"], 3.7 * d["gt2"]
    gt1, gt2, p1, p2 = as_dicts(d, is_metric_scale=metric)
    px = Regr3D(l21, norm_mode="?avg_dis").pixel_losses(gt1, gt2, p1, p2)
    s_gt = scale_by_hand(d["gt1"][0], d["gt2"][0], d["valid1"][0], d["valid2"][0])
    expected = 2.7 * np.linalg.norm(d["gt1"][0], axis=-1) / s_gt
    valid = d["valid1"][0]
    np.testing.assert_allclose(px.loss1[0].detach().numpy()[valid], expected[valid], rtol=1e-10)
    assert px.loss1[1].abs().max().item() == pytest.approx(0.0, abs=1e-12)


def test_without_question_mark_metric_flag_is_ignored() -> None:
    d = make_pair(seed=5)
    flagged = Regr3D(l21, norm_mode="avg_dis")(*as_dicts(d, is_metric_scale=torch.tensor([1, 1])))
    plain = Regr3D(l21, norm_mode="avg_dis")(*as_dicts(d))
    assert flagged[0].item() == plain[0].item()


def test_gt_scale_keeps_the_ground_truth() -> None:
    d = make_pair(seed=7)
    l1, l2, _, _ = pixel_losses_by_hand(d, gt_scale=True)
    loss, _ = Regr3D(l21, norm_mode="avg_dis", gt_scale=True)(*as_dicts(d))
    assert loss.item() == pytest.approx(np.mean(l1) + np.mean(l2), rel=1e-10)


def test_max_metric_scale_drops_far_scenes() -> None:
    d = make_pair(seed=5)
    t = {k: torch.from_numpy(v) for k, v in d.items()}
    args = (t["pred1"], t["pred2"], t["gt1"], t["gt2"], t["valid1"], t["valid2"])
    near = normalize_pair(*args, norm_mode="?avg_dis", is_metric=torch.tensor([True, True]))
    far = normalize_pair(*args, norm_mode="?avg_dis", is_metric=torch.tensor([True, True]), max_metric_scale=0.1)
    torch.testing.assert_close(near.pred_scale, near.gt_scale)
    own = average_distance(t["pred1"], t["pred2"], t["valid1"], t["valid2"])
    torch.testing.assert_close(far.pred_scale, own)


def test_invalid_nan_ground_truth_does_not_leak() -> None:
    d = make_pair()
    d["gt1"][0, 0, 1] = np.nan  # an invalid pixel
    d["gt2"][1, 0, 0] = np.inf  # another one
    criterion = ConfLoss(Regr3D(l21, norm_mode="avg_dis"), alpha=ALPHA)
    gt1, gt2, p1, p2 = as_dicts(d)
    loss, _ = criterion(gt1, gt2, p1, p2)
    loss.backward()
    assert math.isfinite(loss.item())
    assert torch.isfinite(p1["pts3d"].grad).all() and torch.isfinite(p2["pts3d_in_other_view"].grad).all()


def test_sky_pixels_get_the_constant_loss() -> None:
    d = make_pair()
    sky = np.zeros((2, 2, 2), bool)
    sky[0, 0, 1] = True  # the invalid pixel of view 1, sample 0
    gt1, gt2, p1, p2 = as_dicts(d, sky_mask=torch.from_numpy(sky))
    gt2["sky_mask"] = torch.zeros(2, 2, 2, dtype=torch.bool)
    px = Regr3D(l21, norm_mode="avg_dis", sky_loss_value=2.0).pixel_losses(gt1, gt2, p1, p2)
    assert bool(px.mask1.all()) and px.loss1[0, 0, 1].item() == 2.0
    # Sky pixels do not enter the normalisation: valid pixels keep their hand values.
    l1, _, _, _ = pixel_losses_by_hand(d)
    assert px.loss1[d["valid1"]].detach().numpy() == pytest.approx(l1, rel=1e-10)


def test_world_frame_ground_truth_is_mapped_to_view_one() -> None:
    d = make_pair(seed=9)
    angle = 0.3
    pose = np.eye(4)
    pose[:3, :3] = [
        [math.cos(angle), -math.sin(angle), 0],
        [math.sin(angle), math.cos(angle), 0],
        [0, 0, 1],
    ]
    pose[:3, 3] = [0.5, -0.2, 1.0]
    world = {k: d[k] @ pose[:3, :3].T + pose[:3, 3] for k in ("gt1", "gt2")}
    in_cam = Regr3D(l21, norm_mode="avg_dis")(*as_dicts(d))[0]
    gt1, gt2, p1, p2 = as_dicts(d | world, camera_pose=torch.from_numpy(np.stack([pose, pose])))
    in_world = Regr3D(l21, norm_mode="avg_dis", world_frame=True)(gt1, gt2, p1, p2)[0]
    assert in_world.item() == pytest.approx(in_cam.item(), rel=1e-10)


def test_loss_in_log_by_hand() -> None:
    pred = torch.tensor([[[[0.0, 0.0, 2.0]]]])
    gt = torch.tensor([[[[0.0, 0.0, 1.0]]]])
    valid = torch.ones(1, 1, 1, dtype=torch.bool)
    l1, _ = regr3d_pixel_losses(pred, pred, gt, gt, valid, valid, norm_mode=None, loss_in_log=True)
    assert l1.item() == pytest.approx(math.log1p(2.0) - math.log1p(1.0))


def test_empty_view_gives_zero_with_a_graph() -> None:
    d = make_pair()
    d["valid2"][:] = False
    gt1, gt2, p1, p2 = as_dicts(d)
    loss, details = ConfLoss(Regr3D(l21), alpha=ALPHA)(gt1, gt2, p1, p2)
    assert details["conf_loss_2"].item() == 0.0
    loss.backward()


def test_an_empty_view_is_said_once_per_loss(caplog) -> None:
    """Pseudo-label batches have no right-eye depth at every step: one warning, not one a step."""
    import logging

    d = make_pair()
    d["valid2"][:] = False
    gt1, gt2, p1, p2 = as_dicts(d)
    criterion = ConfLoss(Regr3D(l21), alpha=ALPHA)
    with caplog.at_level(logging.DEBUG, logger="surgical3d.train.losses"):
        for _ in range(3):
            criterion(gt1, gt2, p1, p2)
    levels = [r.levelno for r in caplog.records if "has no valid pixel" in r.getMessage()]
    assert levels == [logging.WARNING, logging.DEBUG, logging.DEBUG]


def test_unknown_norm_mode() -> None:
    with pytest.raises(ValueError, match=r"unknown norm_mode 'median_dis'; known: "):
        Regr3D(l21, norm_mode="median_dis")
