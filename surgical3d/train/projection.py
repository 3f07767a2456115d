"""Pixel coordinates of point maps: the one projection the training-side geometry uses."""

from __future__ import annotations

import torch
from torch import Tensor


def project(pts: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel coordinates (u, v) (B, H, W) of camera-frame points ``pts`` (B, H, W, 3) through
    intrinsics ``K`` (B, 3, 3) (skew included), in float64, and (B, H, W) bool for the points in
    front of the camera (z > 1e-9; the others get the coordinates of z = 1, to be masked)."""
    pts, K = pts.to(torch.float64), K.to(torch.float64)
    z = pts[..., 2]
    ahead = z > 1e-9
    z = torch.where(ahead, z, torch.ones_like(z))
    x, y = pts[..., 0] / z, pts[..., 1] / z
    u = K[:, 0, 0, None, None] * x + K[:, 0, 1, None, None] * y + K[:, 0, 2, None, None]
    v = K[:, 1, 1, None, None] * y + K[:, 1, 2, None, None]
    return u, v, ahead


__all__ = ["project"]
