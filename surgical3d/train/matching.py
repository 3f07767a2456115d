"""MASt3R's matching loss on the local descriptors, from the pairs' exact geometry.

MASt3R trains its descriptor head with an InfoNCE loss over ground-truth correspondences
(mast3r/losses.py; facts in ``shared/reference/GEOMETRY_TRANSFORMER.md`` §5.5): descriptors
``d1`` at pixels of view 1 and ``d2`` at the pixels of view 2 that see the same points, the
similarity ``S_ij = d1_i . d2_j / tau`` (tau = 0.05), and per correspondence i

    l_i = -log(e^S_ii / sum_k e^S_ki) - log(e^S_ii / sum_k e^S_ik)

("proper" mode: each match must win its row and its column), weighted by the descriptor
confidence as ``ConfMatchingLoss`` does: ``C = (desc_conf1 + desc_conf2) / 2`` at the matched
pixels, loss = mean(l C - alpha log C), alpha = 10. MASt3R's training command adds it with weight
0.075 to the 3D regression loss. Without it, finetuning a MASt3R checkpoint trains the shared
decoder for the 3D loss only and leaves the descriptors free to drift.

Correspondences come from the views as :mod:`surgical3d.data.views` builds them: view 1's
``pts3d`` (its own camera frame) carried into view 2 by the inverse of view 2's ``camera_pose``
(view 2 to view 1) and projected with view 2's ``camera_intrinsics``; a pixel matches where that
lands inside view 2 on a pixel whose depth agrees within ``VISIBLE_REL`` (so occluded points do
not match). Up to ``n`` of them per pair are drawn at random, the trainer seeding each draw by
(run seed, step, micro-batch) so a resumed run draws the same.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .projection import project

#: InfoNCE temperature and ConfMatchingLoss alpha of MASt3R's training command.
TEMPERATURE = 0.05
CONF_ALPHA = 10.0
#: A projected point is visible in view 2 when view 2's depth there is within this fraction of it.
VISIBLE_REL = 0.01
_GT_KEYS = ("pts3d", "camera_pose", "camera_intrinsics", "depthmap", "valid_mask")


def visible_matches(v1: dict, v2: dict) -> tuple[Tensor, Tensor]:
    """(B, H*W) bool: view 1's pixels whose point lands on a pixel of view 2 that sees it, and
    (B, H*W) long: that pixel's flat index in view 2's grid (meaningless where not visible); on
    the CPU whatever the views' device."""
    v1, v2 = ({k: v[k].detach().cpu() for k in _GT_KEYS} for v in (v1, v2))  # ground truth, on the CPU
    pts = v1["pts3d"].double()  # (B, H, W, 3) in view 1's frame
    B = pts.shape[0]
    pose = v2["camera_pose"].double()  # (B, 4, 4): view 2's camera -> view 1's frame
    R, t = pose[:, :3, :3], pose[:, :3, 3]
    x2 = torch.einsum("bji,bhwj->bhwi", R, pts - t[:, None, None, :])  # R^T (X - t)
    z = x2[..., 2]
    u, v, ahead = project(x2, v2["camera_intrinsics"])
    ui, vi = torch.round(u).long(), torch.round(v).long()
    H2, W2 = v2["depthmap"].shape[1:3]
    inside = ahead & (ui >= 0) & (ui < W2) & (vi >= 0) & (vi < H2) & v1["valid_mask"].bool()
    flat2 = (vi.clamp(0, H2 - 1) * W2 + ui.clamp(0, W2 - 1)).reshape(B, -1)
    d2 = v2["depthmap"].double().reshape(B, -1).gather(1, flat2)
    ok2 = v2["valid_mask"].bool().reshape(B, -1).gather(1, flat2)
    z = z.reshape(B, -1)
    visible = inside.reshape(B, -1) & ok2 & ((d2 - z).abs() <= VISIBLE_REL * z)
    return visible, flat2


def match_counts(v1: dict, v2: dict, n: int) -> list[int]:
    """Per pair, how many correspondences :func:`correspondences` draws (0 where fewer than 2)."""
    visible, _ = visible_matches(v1, v2)
    counts = [min(int(k), n) for k in visible.sum(1)]
    return [k if k >= 2 else 0 for k in counts]


def correspondences(
    v1: dict, v2: dict, n: int, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Per pair, up to ``n`` pixel correspondences, drawn with ``generator`` (None: torch's
    global one): flat indices into view 1's and view 2's (H, W) grids, (B, n) long each, and
    (B, n) bool for the slots that hold one (the rest pad)."""
    visible, flat2 = visible_matches(v1, v2)
    B = visible.shape[0]
    idx1 = torch.zeros(B, n, dtype=torch.long)
    idx2 = torch.zeros(B, n, dtype=torch.long)
    valid = torch.zeros(B, n, dtype=torch.bool)
    for b in range(B):
        cand = torch.nonzero(visible[b]).squeeze(1)
        if len(cand) > n:
            cand = cand[torch.randperm(len(cand), generator=generator)[:n]]
        k = len(cand)
        idx1[b, :k], idx2[b, :k], valid[b, :k] = cand, flat2[b, cand], True
    return idx1, idx2, valid


def info_nce_proper(d1: Tensor, d2: Tensor, temperature: float = TEMPERATURE) -> Tensor:
    """(N,) loss of each correspondence i of descriptors d1, d2 (N, D): minus the log-softmax of
    S_ii over its column plus over its row, S = d1 d2^T / temperature."""
    S = d1 @ d2.T / temperature
    diag = torch.arange(len(S), device=S.device)
    return -(torch.log_softmax(S, dim=0)[diag, diag] + torch.log_softmax(S, dim=1)[diag, diag])


class ConfMatchingLoss:
    """MASt3R's confidence-weighted InfoNCE over ``n`` ground-truth correspondences per pair
    (see the module docstring); ``__call__`` returns the mean over the batch's correspondences,
    or a zero that keeps the graph when the batch has none."""

    def __init__(self, n: int = 1024, temperature: float = TEMPERATURE, alpha: float = CONF_ALPHA):
        self.n, self.temperature, self.alpha = n, temperature, alpha

    def __call__(self, v1: dict, v2: dict, r1: dict, r2: dict, generator: torch.Generator | None = None) -> Tensor:
        idx1, idx2, valid = correspondences(v1, v2, self.n, generator)
        B = idx1.shape[0]
        desc1, desc2 = r1["desc"].reshape(B, -1, r1["desc"].shape[-1]), r2["desc"].reshape(B, -1, r2["desc"].shape[-1])
        conf1, conf2 = r1["desc_conf"].reshape(B, -1), r2["desc_conf"].reshape(B, -1)
        dev = desc1.device
        terms = []
        for b in range(B):
            k = int(valid[b].sum())
            if k < 2:  # one match has no negatives
                continue
            i1, i2 = idx1[b, :k].to(dev), idx2[b, :k].to(dev)
            loss = info_nce_proper(desc1[b, i1].float(), desc2[b, i2].float(), self.temperature)
            C = 0.5 * (conf1[b, i1].float() + conf2[b, i2].float())
            terms.append(loss * C - self.alpha * torch.log(C))
        if not terms:
            return (desc1.sum() + desc2.sum()) * 0.0
        return torch.cat(terms).mean()


__all__ = [
    "CONF_ALPHA",
    "TEMPERATURE",
    "VISIBLE_REL",
    "ConfMatchingLoss",
    "correspondences",
    "info_nce_proper",
    "match_counts",
    "visible_matches",
]
