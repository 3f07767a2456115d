"""A scale-invariant log-depth term added to ConfLoss(Regr3D): weight on the shape of depth.

Regr3D's L21 distance spends most of its gradient on x and y, which a small model from scratch
gets wrong through the field of view and the ray directions; median-scaled AbsRel measures only
the shape of z. The term here is, per sample over the valid pixels of a view,

    D = mean | log z_pred - log z_gt - median(log z_pred - log z_gt) |

(z: the point maps' third coordinate in view 1's frame; the median shift, taken without
gradient, removes the scale, so D is what median-scaled AbsRel measures, in log space). Pixels
whose predicted z is not positive get no gradient from it (Regr3D still pulls them). The total
is ``ConfLoss + weight * (D_view1 + D_view2)``; with weight 0 the criterion is ConfLoss itself.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from .losses import ConfLoss

#: Smallest predicted z that enters the logarithm (in the prediction's own units).
_MIN_Z = 1e-6


def log_depth_shape_error(pred_z: Tensor, gt_z: Tensor, mask: Tensor) -> Tensor:
    """Mean over samples of D (above): pred_z, gt_z (B, H, W), mask (B, H, W) bool -> scalar.
    Samples with fewer than 2 usable pixels add 0 (the graph is kept)."""
    terms = []
    for p, g, m in zip(pred_z, gt_z, mask, strict=True):
        m = m & (g > 0) & (p > _MIN_Z) & torch.isfinite(p)
        if int(m.sum()) < 2:
            terms.append(p.sum() * 0.0)
            continue
        d = torch.log(p[m]) - torch.log(g[m])
        terms.append((d - d.detach().median()).abs().mean())
    return torch.stack(terms).mean()


class WithDepthTerm(ConfLoss):
    """``ConfLoss`` plus ``weight`` times the log-depth shape error of each view; built from the
    ConfLoss it extends (its pixel loss and alpha), called as ConfLoss is."""

    def __init__(self, conf_loss: ConfLoss, weight: float):
        if weight < 0:
            raise ValueError(f"weight must be >= 0, got {weight}")
        super().__init__(conf_loss.pixel_loss, conf_loss.alpha)
        self.weight = float(weight)

    def view_terms(
        self,
        gt1: Mapping[str, Any],
        gt2: Mapping[str, Any],
        pred1: Mapping[str, Tensor],
        pred2: Mapping[str, Tensor],
    ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """ConfLoss's two view terms, each plus ``weight`` times that view's depth term."""
        c1, c2, details = super().view_terms(gt1, gt2, pred1, pred2)
        if not self.weight:
            return c1, c2, details
        m1, m2 = self.pixel_loss.reduction_masks(gt1, gt2)
        d1 = log_depth_shape_error(pred1["pts3d"][..., 2], gt1["pts3d"][..., 2], m1 & gt1["valid_mask"].bool())
        d2 = log_depth_shape_error(
            pred2["pts3d_in_other_view"][..., 2], gt2["pts3d"][..., 2], m2 & gt2["valid_mask"].bool()
        )
        details = {**details, "depth_term_1": d1.detach(), "depth_term_2": d2.detach()}
        return c1 + self.weight * d1, c2 + self.weight * d2, details
