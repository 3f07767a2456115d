"""Endoscope artefacts on RGB only (never on depth, instances or cameras).

Each effect takes the image and its drawn parameters; the per-eye noise comes from the
sample's recorded ``noise_seed`` so a sample's pixels depend only on (recipe, index).
"""

from __future__ import annotations

import numpy as np


def vignette(rgb: np.ndarray, K: np.ndarray, strength: float) -> np.ndarray:
    """Darken towards the image corners about the principal point: the gain falls from 1 at
    (cx, cy) to ``1 - strength`` at the farthest corner (a cos^4-like radial profile)."""
    if strength <= 0:
        return rgb
    H, W = rgb.shape[:2]
    u = (np.arange(W) - K[0, 2]) / K[0, 0]
    v = (np.arange(H) - K[1, 2]) / K[1, 1]
    r2 = v[:, None] ** 2 + u[None, :] ** 2
    falloff = 1.0 / (1.0 + r2) ** 2  # cos^4 of the ray angle
    corner = falloff.min()
    gain = 1.0 - strength * (1.0 - falloff) / max(1.0 - corner, 1e-9)
    return np.clip(rgb.astype(np.float32) * gain[..., None], 0, 255)


def sensor_noise(rgb: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """Additive Gaussian noise of ``std`` × 255."""
    if std <= 0:
        return rgb
    return np.clip(rgb.astype(np.float32) + rng.normal(0.0, std * 255.0, rgb.shape).astype(np.float32), 0, 255)


def apply_effects(rgb: np.ndarray, K: np.ndarray, params: dict, eye: int) -> np.ndarray:
    """All effects of ``params`` (the sample's ``effects`` record) on one eye's RGB (H, W, 3) uint8."""
    rng = np.random.default_rng([int(params["noise_seed"]), eye])
    out = vignette(rgb, K, float(params["vignetting"]))
    out = sensor_noise(out, float(params["noise_std"]), rng)
    return np.rint(out).astype(np.uint8) if out.dtype != np.uint8 else out
