"""Crop / resize of stereo views that keeps the intrinsics exact, and point maps from depth.

Pixel centres sit at integer coordinates (docs/DESIGN.md), so resizing a window that starts at
source pixel ``x0`` by a factor ``s`` maps a source column ``u`` to ``(u - x0 + 0.5) * s - 0.5``;
that is the mapping OpenCV's ``resize`` uses too, so the resized images and the updated ``K``
describe the same rays. Depth is resampled in inverse depth (bilinear, exact on planes) away
from edges and holes, and by the nearest source pixel elsewhere, so no "flying" points appear
between surfaces.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: DUSt3R / MASt3R's 512-wide training aspect buckets, (W, H).
DUST3R_512: tuple[tuple[int, int], ...] = ((512, 384), (512, 336), (512, 288), (512, 256), (512, 160))
#: The 224 model's single resolution.
DUST3R_224: tuple[tuple[int, int], ...] = ((224, 224),)

#: Relative spread of the interpolated and nearest depth beyond which a pixel counts as an edge.
EDGE_TOLERANCE = 0.03


def parse_resolution(
    resolution: int | tuple[int, int] | Sequence[tuple[int, int]] | None,
) -> tuple[tuple[int, int], ...] | None:
    """Training resolutions as (W, H) buckets.

    ``512`` gives DUSt3R's aspect buckets :data:`DUST3R_512`, ``224`` gives (224, 224), a pair
    ``(W, H)`` one fixed size, a list of pairs those buckets, ``None`` the stored size (no crop).
    """
    if resolution is None:
        return None
    if isinstance(resolution, int):
        if resolution == 512:
            return DUST3R_512
        if resolution == 224:
            return DUST3R_224
        raise ValueError(f"resolution {resolution}: use 512 (DUSt3R buckets), 224, (W, H) or a list of (W, H)")
    items: list[Any] = list(resolution)
    if len(items) == 2 and all(isinstance(v, int | np.integer) for v in items):
        items = [tuple(items)]
    out = []
    for wh in items:
        w, h = (int(v) for v in wh)
        if w <= 0 or h <= 0:
            raise ValueError(f"resolution {wh}: width and height must be positive")
        out.append((w, h))
    if not out:
        raise ValueError("resolution: an empty list of sizes")
    return tuple(out)


def closest_bucket(buckets: Sequence[tuple[int, int]], width: int, height: int) -> int:
    """Index of the bucket whose aspect ratio is nearest (in log) to ``width / height``."""
    aspect = np.log(width / height)
    return int(np.argmin([abs(np.log(w / h) - aspect) for w, h in buckets]))


@dataclass(frozen=True)
class CropResize:
    """A source window ``[x0, x0 + w) x [y0, y0 + h)`` resized to ``out_w x out_h``."""

    x0: int
    y0: int
    w: int
    h: int
    out_w: int
    out_h: int

    @property
    def sx(self) -> float:
        return self.out_w / self.w

    @property
    def sy(self) -> float:
        return self.out_h / self.h

    @property
    def identity(self) -> bool:
        return self.w == self.out_w and self.h == self.out_h

    def apply_K(self, K: np.ndarray) -> np.ndarray:
        """The intrinsics (3, 3) float64 of the output image: scale the focal lengths, shift and
        scale the principal point under the pixel-centre convention."""
        K = np.asarray(K, dtype=np.float64)
        out = K.copy()
        out[0, 0], out[0, 1] = K[0, 0] * self.sx, K[0, 1] * self.sx
        out[1, 1] = K[1, 1] * self.sy
        out[0, 2] = (K[0, 2] - self.x0 + 0.5) * self.sx - 0.5
        out[1, 2] = (K[1, 2] - self.y0 + 0.5) * self.sy - 0.5
        return out

    def source_pixel(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Source-image coordinates of output pixel centres (u, v)."""
        return (np.asarray(u) + 0.5) / self.sx - 0.5 + self.x0, (np.asarray(v) + 0.5) / self.sy - 0.5 + self.y0


def plan_crop(
    width: int,
    height: int,
    out_w: int,
    out_h: int,
    *,
    mode: str = "center",
    rng: np.random.Generator | None = None,
    zoom: float = 1.0,
) -> CropResize:
    """The largest window of the target aspect inside a ``width x height`` image, shrunk by
    ``zoom`` (>= 1: a window ``zoom`` times smaller each way, so the output's pixels are ``zoom``
    times finer than the fitted crop's), centred (``mode="center"``) or placed uniformly at random
    (``"random"``, needs ``rng``), resized to ``out_w x out_h``. The window is the target size
    divided by one scale, rounded to whole pixels; ``CropResize.apply_K`` accounts for the
    residual per-axis scale exactly."""
    if not zoom >= 1.0 or not math.isfinite(zoom):
        raise ValueError(f"zoom = {zoom}: must be a finite number >= 1")
    s = max(out_w / width, out_h / height) * zoom
    w = min(width, max(1, round(out_w / s)))
    h = min(height, max(1, round(out_h / s)))
    if mode == "center":
        x0, y0 = (width - w) // 2, (height - h) // 2
    elif mode == "random":
        if rng is None:
            raise ValueError("crop mode 'random' needs an rng")
        x0, y0 = int(rng.integers(0, width - w + 1)), int(rng.integers(0, height - h + 1))
    else:
        raise ValueError(f"crop mode {mode!r}; known: center, random")
    return CropResize(x0, y0, w, h, out_w, out_h)


def _window(img: np.ndarray, cr: CropResize) -> np.ndarray:
    return img[cr.y0 : cr.y0 + cr.h, cr.x0 : cr.x0 + cr.w]


def resize_image(img: np.ndarray, cr: CropResize) -> np.ndarray:
    """Colour image (H, W, 3) uint8 → (out_h, out_w, 3): area averaging when shrinking
    (anti-aliased), bilinear when enlarging."""
    import cv2

    win = _window(img, cr)
    if cr.identity:
        return np.ascontiguousarray(win)
    interp = cv2.INTER_AREA if cr.sx < 1 and cr.sy < 1 else cv2.INTER_LINEAR
    return cv2.resize(win, (cr.out_w, cr.out_h), interpolation=interp)


def resize_nearest(img: np.ndarray, cr: CropResize) -> np.ndarray:
    """Label-like image (H, W) (instance ids, confidence) → (out_h, out_w), nearest source
    pixel under the pixel-centre convention."""
    import cv2

    win = _window(img, cr)
    if cr.identity:
        return np.ascontiguousarray(win)
    if win.dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        win = win.astype(np.float32)
    return cv2.resize(win, (cr.out_w, cr.out_h), interpolation=cv2.INTER_NEAREST_EXACT)


def _taps(n_out: int, scale: float, n_src: int) -> tuple[np.ndarray, np.ndarray]:
    """Source taps of output pixel centres along one axis: (left tap, weight of the right tap).
    Weights leave [0, 1] only in the outermost half pixel when enlarging (extrapolation)."""
    pos = (np.arange(n_out, dtype=np.float64) + 0.5) / scale - 0.5
    i0 = np.clip(np.floor(pos), 0, max(n_src - 2, 0)).astype(np.intp)
    return i0, (pos - i0).astype(np.float32)


_INV_LUT: dict[float, np.ndarray] = {}


def _inverse_table(scale: float) -> np.ndarray:
    """1 / (q x scale) for every uint16 q (0 → 0), float32 (65536,)."""
    if scale not in _INV_LUT:
        q = np.arange(65536, dtype=np.float64) * scale
        lut = np.zeros(65536, np.float32)
        np.divide(1.0, q, out=lut, where=q > 0, casting="unsafe")
        _INV_LUT[scale] = lut
    return _INV_LUT[scale]


def resize_depth(
    depth: np.ndarray, cr: CropResize, scale: float = 1.0, edge_tolerance: float = EDGE_TOLERANCE
) -> np.ndarray:
    """z-depth (H, W) (0 = none; metres = value x ``scale``, so quantised uint16 depth can be
    passed as stored) → (out_h, out_w) float32 metres.

    Bilinear in inverse depth over the 2 x 2 source pixels around each output pixel centre
    (linear extrapolation in the outermost half pixel when enlarging), which is exact on planes,
    where all four are valid and their inverse depths agree within ``edge_tolerance``; the
    nearest source pixel elsewhere, so edges and holes never blend two surfaces.
    """
    win = _window(depth, cr)
    if cr.identity:
        return np.multiply(win, np.float32(scale), dtype=np.float32)
    i0, a = _taps(cr.out_w, cr.sx, cr.w)
    j0, b = _taps(cr.out_h, cr.sy, cr.h)
    ni = np.clip(np.floor((np.arange(cr.out_w) + 0.5) / cr.sx), 0, cr.w - 1).astype(np.intp)
    nj = np.clip(np.floor((np.arange(cr.out_h) + 0.5) / cr.sy), 0, cr.h - 1).astype(np.intp)
    near = np.multiply(win[nj][:, ni], np.float32(scale), dtype=np.float32)
    if cr.w < 2 or cr.h < 2:
        return near
    # Every tap is gathered at the output size: touching the source window only through the
    # gathers is what keeps this fast on large frames.
    if win.dtype == np.uint16:
        lut = _inverse_table(float(scale))
        r0, r1 = win[j0], win[j0 + 1]
        n00, n01, n10, n11 = lut[r0[:, i0]], lut[r0[:, i0 + 1]], lut[r1[:, i0]], lut[r1[:, i0 + 1]]
    else:
        r0, r1 = win[j0].astype(np.float32) * np.float32(scale), win[j0 + 1].astype(np.float32) * np.float32(scale)
        taps = [r0[:, i0], r0[:, i0 + 1], r1[:, i0], r1[:, i0 + 1]]
        n00, n01, n10, n11 = (np.divide(1.0, t, out=np.zeros_like(t), where=t > 0) for t in taps)
    lo = np.minimum(np.minimum(n00, n01), np.minimum(n10, n11))
    hi = np.maximum(np.maximum(n00, n01), np.maximum(n10, n11))
    a, b = a[None, :], b[:, None]
    lin = (1 - b) * ((1 - a) * n00 + a * n01) + b * ((1 - a) * n10 + a * n11)
    ok = (lo > 0) & (hi - lo <= edge_tolerance * lo) & (lin > 0)
    np.divide(1.0, lin, out=near, where=ok)
    return near


def pointmap(depth_m: np.ndarray, K: np.ndarray, T: np.ndarray | None = None) -> np.ndarray:
    """Points (H, W, 3) float32 of z-depth (H, W) through intrinsics K (3, 3), moved by the
    rigid transform ``T`` (4, 4; None = identity): T · (depth · K⁻¹ [u, v, 1]). Pixels without
    depth give (0, 0, 0). Computed as depth · (R K⁻¹ [u, v, 1]) + t, separably in u and v."""
    H, W = depth_m.shape
    K = np.asarray(K, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float32)
    ys = (np.arange(H, dtype=np.float64) - K[1, 2]) / K[1, 1]
    if K[0, 1] == 0:
        xs = ((np.arange(W, dtype=np.float64) - K[0, 2]) / K[0, 0])[None, :]
    else:
        xs = (np.arange(W, dtype=np.float64)[None, :] - K[0, 2] - K[0, 1] * ys[:, None]) / K[0, 0]
    R, t = (np.eye(3), np.zeros(3)) if T is None else (np.asarray(T, np.float64)[:3, :3], np.asarray(T)[:3, 3])
    pts = np.empty((H, W, 3), dtype=np.float32)
    valid = d > 0
    for c in range(3):
        ray = (R[c, 0] * xs + R[c, 1] * ys[:, None] + R[c, 2]).astype(np.float32)
        out = pts[..., c]
        np.multiply(ray, d, out=out)
        if t[c] != 0:
            out += np.float32(t[c]) * valid
    return pts
