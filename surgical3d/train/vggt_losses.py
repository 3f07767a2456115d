"""VGGT's training losses on surgical3d stereo pairs (a sequence of S = 2 frames: left, right).

Written from the formulas of the VGGT paper and docs/VGGT.md §7-8 (no official code):

- **Ground truth, normalised as VGGT does.** Everything is in frame 0's camera frame (VGGT's
  world; surgical3d's point maps already are), then divided by the scene scale s = the mean
  distance from that camera of the valid 3-D points of *both* frames (VGGT.md §8 "the mean
  distance of its valid 3-D points"; a pair without a valid point keeps s = 1). Depth,
  points and camera translations are divided by s; the prediction is used as it is (VGGT
  learns to predict in that normalised unit).
- **Depth** (per frame, over valid pixels): γ·|D̂ − D|·c − α·log c with c = ``depth_conf``
  (≥ 1), plus the **gradient term** on the same residual r = D̂ − D: for every pixel p whose
  right (or lower) neighbour q is valid too, |r(q) − r(p)|·c(p), at strides 1, 2 and 4
  (``GRADIENT_STRIDES``; the map subsampled by the stride), each stride's mean added. This is
  the paper's ‖Σ ⊙ (D̂ − D)‖ + ‖Σ ⊙ (∇D̂ − ∇D)‖ − α log Σ, with the log term counted once.
- **Points**: the same two terms on ``world_points`` against the ground-truth point map (frame 0's
  camera frame), ‖·‖ the Euclidean norm of the 3-vector residual, c = ``world_points_conf``.
- **Camera**: Huber (δ = 1) between the final ``pose_enc`` and the ground-truth encoding
  (:func:`surgical3d.model.vggt.extri_intri_to_pose_encoding` of the normalised camera-from-frame-0
  extrinsics and the crop's intrinsics), mean over frames and the 9 numbers.

The loss is the plain sum of the terms (camera + depth + point, weights 1 as in the paper's
L = L_camera + L_depth + L_pmap; no tracking term). Not used: the official training code's
per-iteration camera weights, its dropping of the largest depth residuals, and its surface
normal variant of the point gradient term. Every term is a mean over the pixels (or numbers)
counted by :func:`term_counts`, which depends on the ground truth only, so a trainer can weight
accumulated micro-batches exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ..model.vggt import extri_intri_to_pose_encoding
from .losses import average_distance

#: Strides of the gradient term (1: neighbouring pixels; 2, 4: the map subsampled).
GRADIENT_STRIDES = (1, 2, 4)
#: Huber threshold of the camera loss.
CAMERA_HUBER_DELTA = 1.0
#: Weight γ of the residual in the confidence-weighted terms.
GAMMA = 1.0
#: The terms of the loss, in the order of :func:`loss_terms` and :func:`term_counts`.
TERM_NAMES = (
    "camera",
    "depth",
    *(f"depth_grad_{s}" for s in GRADIENT_STRIDES),
    "point",
    *(f"point_grad_{s}" for s in GRADIENT_STRIDES),
)


def confidence_regression(pred: Tensor, gt: Tensor, conf: Tensor, mask: Tensor, alpha: float) -> Tensor:
    """Mean over ``mask`` of γ·‖pred − gt‖·c − α·log c; 0 (with a graph) when the mask is empty.

    ``pred``, ``gt`` (..., C); ``conf`` (...) > 0; ``mask`` (...) bool.
    """
    c = conf[mask]
    err = torch.linalg.vector_norm(pred[mask] - gt[mask], dim=-1)
    terms = GAMMA * err * c - alpha * torch.log(c)
    return terms.sum() / max(terms.numel(), 1)


def _neighbour_pairs(mask: Tensor, stride: int) -> tuple[Tensor, Tensor]:
    """Masks (..., h, w-1) and (..., h-1, w) of the anchor pixels whose right / lower
    neighbour is valid too, on the map subsampled by ``stride``."""
    m = mask[..., ::stride, ::stride]
    return m[..., :, :-1] & m[..., :, 1:], m[..., :-1, :] & m[..., 1:, :]


def gradient_term(pred: Tensor, gt: Tensor, conf: Tensor, mask: Tensor, stride: int) -> Tensor:
    """Mean over neighbour pairs (p, q) both in ``mask`` of ‖r(q) − r(p)‖·c(p), r = pred − gt,
    q the right or lower neighbour of p on the map subsampled by ``stride``; horizontal and
    vertical pairs pooled. ``pred``, ``gt`` (..., H, W, C); ``conf``, ``mask`` (..., H, W)."""
    r = torch.where(mask[..., None], pred - gt, torch.zeros((), dtype=pred.dtype, device=pred.device))
    r, c = r[..., ::stride, ::stride, :], conf[..., ::stride, ::stride]
    mx, my = _neighbour_pairs(mask, stride)
    gx = torch.linalg.vector_norm(r[..., :, 1:, :] - r[..., :, :-1, :], dim=-1)
    gy = torch.linalg.vector_norm(r[..., 1:, :, :] - r[..., :-1, :, :], dim=-1)
    total = (gx * c[..., :, :-1])[mx].sum() + (gy * c[..., :-1, :])[my].sum()
    return total / max(int(mx.sum()) + int(my.sum()), 1)


def camera_loss(pred_pose_enc: Tensor, gt_pose_enc: Tensor) -> Tensor:
    """Huber (δ = 1) between (B, S, 9) pose encodings, mean over every number."""
    return F.huber_loss(pred_pose_enc, gt_pose_enc.to(pred_pose_enc.dtype), delta=CAMERA_HUBER_DELTA)


@dataclass
class VGGTTargets:
    """Normalised ground truth of a batch of pairs as VGGT sequences (frame 0 = view 1).

    ``depth`` (B, S, H, W, 1) and ``points`` (B, S, H, W, 3) divided by ``scale`` (B,);
    ``valid`` (B, S, H, W) bool; ``pose_enc`` (B, S, 9) of the normalised cameras.
    """

    depth: Tensor
    points: Tensor
    valid: Tensor
    pose_enc: Tensor
    scale: Tensor


def _per_sample(scale: Tensor, ndim: int) -> Tensor:
    return scale.reshape(-1, *([1] * (ndim - 1)))


def vggt_targets(view1: Mapping[str, Any], view2: Mapping[str, Any]) -> VGGTTargets:
    """The normalised targets of DUSt3R-style views (``depthmap``, ``pts3d`` in view 1's camera
    frame, ``valid_mask``, ``camera_pose`` = camera-to-view-1, ``camera_intrinsics``, ``img``)."""
    views = (view1, view2)
    valid = torch.stack([v["valid_mask"].bool() for v in views], dim=1)
    pts = torch.stack([v["pts3d"].float() for v in views], dim=1)
    depth = torch.stack([v["depthmap"].float() for v in views], dim=1)[..., None]
    zero = torch.zeros((), dtype=pts.dtype, device=pts.device)
    pts = torch.where(valid[..., None], pts, zero)
    depth = torch.where(valid[..., None], depth, zero)
    scale = average_distance(pts[:, 0], pts[:, 1], valid[:, 0], valid[:, 1])
    scale = torch.where(valid.flatten(1).any(1), scale, torch.ones_like(scale))
    cam_to_first = torch.stack([v["camera_pose"].double() for v in views], dim=1)  # (B, S, 4, 4)
    extrinsics = torch.linalg.inv(cam_to_first)[..., :3, :]  # camera-from-frame-0
    extrinsics = torch.cat((extrinsics[..., :3], extrinsics[..., 3:] / _per_sample(scale.double(), 4)), dim=-1)
    intrinsics = torch.stack([v["camera_intrinsics"].double() for v in views], dim=1)
    height, width = view1["img"].shape[-2:]
    pose_enc = extri_intri_to_pose_encoding(extrinsics, intrinsics, (int(height), int(width))).float()
    return VGGTTargets(
        depth / _per_sample(scale, depth.ndim),
        pts / _per_sample(scale, pts.ndim),
        valid,
        pose_enc,
        scale,
    )


def term_counts(targets: VGGTTargets) -> list[int]:
    """What each term of :data:`TERM_NAMES` averages over: the camera numbers, the valid pixels,
    and the valid neighbour pairs of each stride (the same for depth and points)."""
    pixels = int(targets.valid.sum())
    pairs = [sum(int(m.sum()) for m in _neighbour_pairs(targets.valid, s)) for s in GRADIENT_STRIDES]
    return [targets.pose_enc.numel(), pixels, *pairs, pixels, *pairs]


def loss_terms(pred: Mapping[str, Any], targets: VGGTTargets, alpha: float) -> list[Tensor]:
    """The terms of :data:`TERM_NAMES` (scalars; the loss is their sum) for VGGT's prediction
    dict (``pose_enc``, ``depth``, ``depth_conf``, ``world_points``, ``world_points_conf``). A
    head the model lacks gives zero terms."""
    anchor = next(v for v in pred.values() if torch.is_tensor(v))
    zero = anchor.new_zeros(())
    terms = [camera_loss(pred["pose_enc"], targets.pose_enc) if "pose_enc" in pred else zero]
    for key, gt in (("depth", targets.depth), ("world_points", targets.points)):
        if key not in pred:
            terms += [zero] * (1 + len(GRADIENT_STRIDES))
            continue
        value, conf = pred[key], pred[f"{key}_conf"]
        terms.append(confidence_regression(value, gt, conf, targets.valid, alpha))
        terms += [gradient_term(value, gt, conf, targets.valid, s) for s in GRADIENT_STRIDES]
    return terms
