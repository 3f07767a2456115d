"""Point-map regression losses of DUSt3R/MASt3R: Regr3D (L21, avg_dis) and ConfLoss.

Facts from docs/GEOMETRY_TRANSFORMER.md §5. Both views' ground truth lives in view 1's camera
frame (surgical3d stores point maps in the left camera frame). Scale normalisation is per
sample and joint over the valid pixels of both views. With a leading '?' in the norm mode
(MASt3R), metric-scale samples divide the prediction by the ground truth's factor instead of
its own, so the loss sees absolute scale errors. All functions are pure torch.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

logger = logging.getLogger(__name__)

#: Guards of the official normalisation: denominator offset and minimum scale.
_COUNT_EPS = 1e-8
_MIN_SCALE = 1e-8

PixelCriterion = Callable[[Tensor, Tensor], Tensor]


def l21(pred: Tensor, gt: Tensor) -> Tensor:
    """Per-pixel Euclidean distance ("L21"): (..., 3), (..., 3) -> (...)."""
    return torch.linalg.vector_norm(pred - gt, dim=-1)


def _masked_points(pts: Tensor, valid: Tensor) -> Tensor:
    # Zero invalid points *before* the norm: invalid GT may hold NaN/inf, and a NaN multiplied
    # by a zero gradient is still NaN.
    return torch.where(valid[..., None], pts, torch.zeros((), dtype=pts.dtype, device=pts.device))


def average_distance(pts1: Tensor, pts2: Tensor, valid1: Tensor, valid2: Tensor, dis_mode: str = "dis") -> Tensor:
    """Per-sample scale of a pair of point maps over the valid pixels of both views jointly.

    ``pts1`` (B, H1, W1, 3), ``pts2`` (B, H2, W2, 3), ``valid1``/``valid2`` bool of the same
    leading shapes. dis_mode 'dis': s = (sum_valid |p1| + sum_valid |p2|) / (N1 + N2 + 1e-8);
    'log1p' uses log1p(|p|). Clipped at 1e-8. Returns (B,).
    """
    d1 = torch.linalg.vector_norm(_masked_points(pts1, valid1), dim=-1).flatten(1)
    d2 = torch.linalg.vector_norm(_masked_points(pts2, valid2), dim=-1).flatten(1)
    if dis_mode == "log1p":
        d1, d2 = torch.log1p(d1), torch.log1p(d2)
    elif dis_mode != "dis":
        raise ValueError(f"unknown distance mode {dis_mode!r}; known: dis, log1p")
    # Count in the points' dtype: int64 + 1e-8 would silently become float32 and drop the eps.
    count = (valid1.flatten(1).sum(1) + valid2.flatten(1).sum(1)).to(d1.dtype)
    scale = (d1.sum(1) + d2.sum(1)) / (count + _COUNT_EPS)
    return scale.clip(min=_MIN_SCALE)


def _parse_norm_mode(norm_mode: str | None) -> tuple[str | None, bool]:
    """'avg_dis' -> ('dis', True); '?avg_dis' -> ('dis', False); None/'' -> (None, True)."""
    if not norm_mode:
        return None, True
    norm_all = not norm_mode.startswith("?")
    mode = norm_mode.lstrip("?")
    kind, _, dis_mode = mode.partition("_")
    if kind != "avg" or dis_mode not in ("dis", "log1p"):
        raise ValueError(f"unknown norm_mode {norm_mode!r}; known: [?]avg_dis, [?]avg_log1p")
    return dis_mode, norm_all


def _log_space(pts: Tensor) -> Tensor:
    dist = torch.linalg.vector_norm(pts, dim=-1, keepdim=True)
    return pts / dist.clip(min=_MIN_SCALE) * torch.log1p(dist)


def _per_sample(scale: Tensor, pts: Tensor) -> Tensor:
    return scale.reshape(-1, *([1] * (pts.ndim - 1)))


@dataclass
class NormalizedPair:
    """Normalised prediction and GT of a pair, with the factors used.

    ``pred1``/``gt1`` (B, H1, W1, 3), ``pred2``/``gt2`` (B, H2, W2, 3); ``pred_scale`` and
    ``gt_scale`` (B,) are the divisors applied (gt_scale is 1 when the GT is kept as is).
    """

    pred1: Tensor
    pred2: Tensor
    gt1: Tensor
    gt2: Tensor
    pred_scale: Tensor
    gt_scale: Tensor


def normalize_pair(
    pred1: Tensor,
    pred2: Tensor,
    gt1: Tensor,
    gt2: Tensor,
    valid1: Tensor,
    valid2: Tensor,
    *,
    norm_mode: str | None = "avg_dis",
    gt_scale: bool = False,
    is_metric: Tensor | None = None,
    max_metric_scale: float | None = None,
) -> NormalizedPair:
    """Scale-normalise prediction and GT point maps of a pair (§5.1, §5.4).

    Point maps (B, H, W, 3) in view 1's frame; ``valid1``/``valid2`` (B, H, W) bool GT masks,
    which also select the pixels of the *prediction's* scale. Each side is divided by its own
    :func:`average_distance`, except that the GT is kept when ``gt_scale`` and, with a '?' norm
    mode, samples flagged by ``is_metric`` (B,) bool divide the prediction by the GT's divisor
    (the metric "?avg_dis" behaviour). ``max_metric_scale`` drops the metric flag of samples
    whose GT scale exceeds it.
    """
    batch = pred1.shape[0]
    ones = torch.ones(batch, dtype=pred1.dtype, device=pred1.device)
    dis_mode, norm_all = _parse_norm_mode(norm_mode)
    if dis_mode is None:
        return NormalizedPair(pred1, pred2, gt1, gt2, ones, ones)
    pred_factor = average_distance(pred1, pred2, valid1, valid2, dis_mode)
    gt_own = average_distance(gt1, gt2, valid1, valid2, dis_mode)
    gt_factor = ones if gt_scale else gt_own
    if not norm_all and is_metric is not None:
        metric = torch.as_tensor(is_metric, device=pred1.device).reshape(batch).bool()
        if max_metric_scale is not None:
            metric = metric & (gt_own <= max_metric_scale)
        # Metric samples share the GT's divisor, so absolute scale errors are penalised.
        pred_factor = torch.where(metric, gt_factor.to(pred_factor.dtype), pred_factor)
    return NormalizedPair(
        pred1 / _per_sample(pred_factor, pred1),
        pred2 / _per_sample(pred_factor, pred2),
        gt1 / _per_sample(gt_factor, gt1),
        gt2 / _per_sample(gt_factor, gt2),
        pred_factor,
        gt_factor,
    )


def regr3d_pixel_losses(
    pred1: Tensor,
    pred2: Tensor,
    gt1: Tensor,
    gt2: Tensor,
    valid1: Tensor,
    valid2: Tensor,
    *,
    criterion: PixelCriterion = l21,
    norm_mode: str | None = "avg_dis",
    gt_scale: bool = False,
    is_metric: Tensor | None = None,
    max_metric_scale: float | None = None,
    loss_in_log: bool = False,
) -> tuple[Tensor, Tensor]:
    """Per-pixel Regr3D losses of both views: (B, H1, W1), (B, H2, W2).

    Inputs as for :func:`normalize_pair`; ``criterion`` maps two (..., 3) maps to (...)
    (default L21). With ``loss_in_log`` both sides become p/|p| * log1p(|p|) first. Values
    outside the valid masks are computed but meaningless: reduce with the masks.
    """
    pair = normalize_pair(
        pred1,
        pred2,
        gt1,
        gt2,
        valid1,
        valid2,
        norm_mode=norm_mode,
        gt_scale=gt_scale,
        is_metric=is_metric,
        max_metric_scale=max_metric_scale,
    )
    p1, p2, g1, g2 = pair.pred1, pair.pred2, pair.gt1, pair.gt2
    if loss_in_log:
        p1, p2, g1, g2 = (_log_space(t) for t in (p1, p2, g1, g2))
    # Invalid GT may be NaN/inf: keep it out of the per-pixel values entirely.
    return (
        criterion(p1, _masked_points(g1, valid1)),
        criterion(p2, _masked_points(g2, valid2)),
    )


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` (...) over ``mask`` (...) bool, pooled over the batch; 0 if empty.

    The empty case keeps the autograd graph (a zero-valued sum) so backward still works.
    """
    selected = values[mask]
    return selected.sum() / max(selected.numel(), 1)


def confidence_weighted(loss: Tensor, conf: Tensor, mask: Tensor, alpha: float) -> Tensor:
    """ConfLoss term of one view: mean over ``mask`` of loss * C - alpha * log C (§5.2).

    ``loss``, ``conf`` (C > 0) and ``mask`` share the shape (B, H, W). Returns a scalar.
    """
    c = conf[mask]
    terms = loss[mask] * c - alpha * torch.log(c)
    return terms.sum() / max(terms.numel(), 1)


# --------------------------------------------------------------------------------------------
# Criteria on DUSt3R view / prediction dicts, as the trainer calls them


@dataclass
class PixelLosses:
    """Per-pixel losses (B, H, W) of both views and the masks (B, H, W) bool to reduce over."""

    loss1: Tensor
    mask1: Tensor
    loss2: Tensor
    mask2: Tensor


class Regr3D:
    """3D regression criterion on DUSt3R dicts: ``loss, details = Regr3D()(gt1, gt2, p1, p2)``.

    ``gt1``/``gt2``: 'pts3d' (B, H, W, 3) in view 1's camera frame (or in world coordinates
    with ``world_frame=True``, then mapped by inv(gt1['camera_pose'] (B, 4, 4))), 'valid_mask'
    (B, H, W) bool, optional 'is_metric_scale' (B,) bool and 'sky_mask' (B, H, W) bool.
    ``pred1``: 'pts3d'; ``pred2``: 'pts3d_in_other_view' (B, H, W, 3).

    ``norm_mode``: 'avg_dis' (DUSt3R), '?avg_dis' (MASt3R metric), 'avg_log1p', or None.
    ``sky_loss_value`` > 0 adds sky pixels that are not valid with that constant loss (MASt3R
    uses 2 with ConfLoss); 0 disables it, the right choice without sky in the data.
    """

    def __init__(
        self,
        criterion: PixelCriterion = l21,
        norm_mode: str | None = "avg_dis",
        gt_scale: bool = False,
        *,
        sky_loss_value: float = 0.0,
        max_metric_scale: float | None = None,
        loss_in_log: bool = False,
        world_frame: bool = False,
    ):
        _parse_norm_mode(norm_mode)  # fail at construction, not at the first step
        self.criterion, self.norm_mode, self.gt_scale = criterion, norm_mode, gt_scale
        self.sky_loss_value, self.max_metric_scale = sky_loss_value, max_metric_scale
        self.loss_in_log, self.world_frame = loss_in_log, world_frame

    def _gt_points(self, gt1: Mapping[str, Any], gt2: Mapping[str, Any]) -> tuple[Tensor, Tensor]:
        pts1, pts2 = gt1["pts3d"], gt2["pts3d"]
        if not self.world_frame:
            return pts1, pts2
        world_to_cam1 = torch.linalg.inv(gt1["camera_pose"].to(pts1.dtype))  # (B, 4, 4)
        rot, trans = world_to_cam1[:, :3, :3], world_to_cam1[:, None, None, :3, 3]
        return (
            torch.einsum("bij,bhwj->bhwi", rot, pts1) + trans,
            torch.einsum("bij,bhwj->bhwi", rot, pts2) + trans,
        )

    def pixel_losses(
        self,
        gt1: Mapping[str, Any],
        gt2: Mapping[str, Any],
        pred1: Mapping[str, Tensor],
        pred2: Mapping[str, Tensor],
    ) -> PixelLosses:
        """Per-pixel losses and reduction masks (sky pixels included when enabled)."""
        g1, g2 = self._gt_points(gt1, gt2)
        valid1, valid2 = gt1["valid_mask"].bool(), gt2["valid_mask"].bool()
        loss1, loss2 = regr3d_pixel_losses(
            pred1["pts3d"],
            pred2["pts3d_in_other_view"],
            g1,
            g2,
            valid1,
            valid2,
            criterion=self.criterion,
            norm_mode=self.norm_mode,
            gt_scale=self.gt_scale,
            is_metric=gt1.get("is_metric_scale"),
            max_metric_scale=self.max_metric_scale,
            loss_in_log=self.loss_in_log,
        )
        mask1, mask2 = self.reduction_masks(gt1, gt2)
        if self._uses_sky(gt1, gt2):
            value = torch.as_tensor(self.sky_loss_value, dtype=loss1.dtype, device=loss1.device)
            loss1, loss2 = torch.where(mask1 & ~valid1, value, loss1), torch.where(mask2 & ~valid2, value, loss2)
        return PixelLosses(loss1, mask1, loss2, mask2)

    def _uses_sky(self, gt1: Mapping[str, Any], gt2: Mapping[str, Any]) -> bool:
        return self.sky_loss_value > 0 and "sky_mask" in gt1 and "sky_mask" in gt2

    def reduction_masks(self, gt1: Mapping[str, Any], gt2: Mapping[str, Any]) -> tuple[Tensor, Tensor]:
        """The pixels (B, H, W) bool of each view that the loss averages over: the valid ones,
        plus sky pixels when ``sky_loss_value`` > 0. They depend on the ground truth only, so a
        trainer can count them before the forward pass (exact gradient accumulation)."""
        valid1, valid2 = gt1["valid_mask"].bool(), gt2["valid_mask"].bool()
        if not self._uses_sky(gt1, gt2):
            return valid1, valid2
        return valid1 | gt1["sky_mask"].bool(), valid2 | gt2["sky_mask"].bool()

    def __call__(
        self,
        gt1: Mapping[str, Any],
        gt2: Mapping[str, Any],
        pred1: Mapping[str, Tensor],
        pred2: Mapping[str, Tensor],
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Scalar loss = mean over view-1 pixels + mean over view-2 pixels, and details."""
        px = self.pixel_losses(gt1, gt2, pred1, pred2)
        l1, l2 = masked_mean(px.loss1, px.mask1), masked_mean(px.loss2, px.mask2)
        return l1 + l2, {"Regr3D_pts3d_1": l1.detach(), "Regr3D_pts3d_2": l2.detach()}


class ConfLoss:
    """Confidence-weighted criterion: sum over views of mean(loss * C - alpha * log C) (§5.2).

    ``ConfLoss(Regr3D(l21, 'avg_dis'), alpha=0.2)`` is the DUSt3R training loss; with
    '?avg_dis' it is MASt3R's regression term. C is ``pred['conf']`` (B, H, W), > 0.
    """

    def __init__(self, pixel_loss: Regr3D, alpha: float = 0.2):
        if alpha < 0:
            raise ValueError(f"alpha must be >= 0, got {alpha}")
        self.pixel_loss, self.alpha = pixel_loss, alpha
        self._said_empty_view = False  # the empty-view warning is said once per loss

    def __call__(
        self,
        gt1: Mapping[str, Any],
        gt2: Mapping[str, Any],
        pred1: Mapping[str, Tensor],
        pred2: Mapping[str, Tensor],
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Scalar loss and details (detached per-view terms) for a batch of pairs."""
        c1, c2, details = self.view_terms(gt1, gt2, pred1, pred2)
        return c1 + c2, details

    def view_terms(
        self,
        gt1: Mapping[str, Any],
        gt2: Mapping[str, Any],
        pred1: Mapping[str, Tensor],
        pred2: Mapping[str, Tensor],
    ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """The two per-view terms (scalars, each a mean over that view's
        :meth:`Regr3D.reduction_masks` pixels) and the details; the loss is their sum."""
        px = self.pixel_loss.pixel_losses(gt1, gt2, pred1, pred2)
        if not bool(px.mask1.any()) or not bool(px.mask2.any()):
            # Pseudo-label rows hold no right-eye depth, so a batch of them has an empty view 2
            # every step: say it once, then at debug level.
            level = logging.DEBUG if self._said_empty_view else logging.WARNING
            logger.log(level, "a view of this batch has no valid pixel: its loss term is 0 (said once per run)")
            self._said_empty_view = True
        c1 = confidence_weighted(px.loss1, pred1["conf"], px.mask1, self.alpha)
        c2 = confidence_weighted(px.loss2, pred2["conf"], px.mask2, self.alpha)
        details = {
            "conf_loss_1": c1.detach(),
            "conf_loss_2": c2.detach(),
            "Regr3D_pts3d_1": masked_mean(px.loss1, px.mask1).detach(),
            "Regr3D_pts3d_2": masked_mean(px.loss2, px.mask2).detach(),
        }
        return c1, c2, details
