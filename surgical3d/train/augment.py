"""Sim-to-real photometric augmentation of training batches (RGB only; geometry untouched).

A rendered pair is cleaner than an endoscope's: exact exposure, no sensor noise, one camera
pipeline. :func:`augment_pair` degrades the images of a batch of pairs the way a camera does, in
the camera's order: relighting and specular highlights (scene), blur (optics), exposure (sensor gain, clipping),
read and shot noise (sensor), contrast / saturation / white balance (ISP), JPEG (the
compression). Drawn per pair: the blur, exposure, colour and JPEG quality are the same for both
eyes (a stereo endoscope's two sensors share one pipeline), and so is the relighting field (one
light for both); highlights and noise are drawn per
view (highlights move with the viewpoint, noise is per sensor). Depth, point maps, masks,
intrinsics and poses are never touched, so the supervision stays exact.

Images are the loader's ``img`` (B, 3, H, W) float32 in [-1, 1]; every output stays in it. At
zero strength (:class:`AugmentOptions` defaults) the images are returned unchanged. Randomness
comes from the ``rng`` the caller seeds (the trainer: per run seed and step), so a resumed run
draws the same augmentations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from ..errors import OptionError

#: Highest JPEG quality drawn (the recipe's own JPEG is q95).
JPEG_MAX_QUALITY = 95


@dataclass(frozen=True)
class AugmentOptions:
    """Strengths of each degradation; 0 turns it off. Each pair draws its values uniformly
    between "none" and the strength given here."""

    exposure_ev: float = 0.0  # exposure shift uniform in [-ev, +ev] stops, then clipped (saturation)
    colour: float = 0.0  # contrast and saturation factors in [1-s, 1+s], per-channel gains in [1-s/4, 1+s/4]
    blur_px: float = 0.0  # Gaussian blur sigma uniform in [0, blur_px] pixels
    noise: float = 0.0  # read-noise sigma uniform in [0, noise] (images in [0, 1]), shot noise sigma*sqrt(x)
    jpeg_quality: int = 0  # JPEG quality uniform in [jpeg_quality, 95]; 0 = no JPEG
    specular: float = 0.0  # expected saturated highlights per view (Poisson), radius 1-3 % of the width
    relight: float = 0.0  # smooth illumination field over the frame, log2 gain within [-a, a], a in [0, relight] stops

    def validate(self, prefix: str = "--aug-") -> None:
        """OptionError naming the option of a value out of its range."""
        for f in fields(self):
            value = getattr(self, f.name)
            flag = prefix + f.name.replace("_", "-")
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
                raise OptionError(flag, value, "must be a finite number >= 0")
        if self.colour > 1:
            raise OptionError(prefix + "colour", self.colour, "must be at most 1 (factors stay >= 0)")
        if self.jpeg_quality and not 1 <= self.jpeg_quality <= JPEG_MAX_QUALITY:
            raise OptionError(prefix + "jpeg-quality", self.jpeg_quality, f"must be 0 (off) or 1 to {JPEG_MAX_QUALITY}")

    @property
    def enabled(self) -> bool:
        """Whether any degradation is on."""
        return any(getattr(self, f.name) for f in fields(self))


def _gaussian_kernel(sigma: float) -> np.ndarray:
    radius = max(1, math.ceil(3 * sigma))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return (k / k.sum()).astype(np.float32)


def blur(x, sigma: float):
    """Separable Gaussian blur of (N, 3, H, W) with reflected borders; sigma <= 0: unchanged."""
    import torch
    import torch.nn.functional as F

    if sigma <= 0:
        return x
    k = torch.from_numpy(_gaussian_kernel(sigma)).to(x)
    r = (len(k) - 1) // 2
    c = x.shape[1]
    pad_h, pad_w = min(r, x.shape[2] - 1), min(r, x.shape[3] - 1)
    y = F.pad(x, (pad_w, pad_w, 0, 0), mode="reflect") if pad_w else x
    kw = k[r - pad_w : r + pad_w + 1] if pad_w < r else k
    y = F.conv2d(y, (kw / kw.sum()).view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    y = F.pad(y, (0, 0, pad_h, pad_h), mode="reflect") if pad_h else y
    kh = k[r - pad_h : r + pad_h + 1] if pad_h < r else k
    return F.conv2d(y, (kh / kh.sum()).view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


def _gray(x):
    # Rec. 601 luma of RGB (N, 3, H, W) -> (N, 1, H, W)
    return 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]


def _highlights(x, count: np.ndarray, rng: np.random.Generator):
    """Add ``count[i]`` white Gaussian spots to image i of (N, 3, H, W) in [0, 1], clipped at 1."""
    import torch

    _, _, H, W = x.shape
    yy = torch.arange(H, dtype=x.dtype, device=x.device).view(H, 1)
    xx = torch.arange(W, dtype=x.dtype, device=x.device).view(1, W)
    out = x.clone()
    for i, n in enumerate(count):
        for _ in range(int(n)):
            cy, cx = rng.uniform(0, H), rng.uniform(0, W)
            r = rng.uniform(0.01, 0.03) * W
            spot = torch.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r)) * 2.0
            out[i] = out[i] + spot
    return out.clamp_(0.0, 1.0)


def _jpeg(x, quality: np.ndarray):
    """JPEG round trip of each image (N, 3, H, W) in [0, 1] at its quality (0: unchanged)."""
    import cv2
    import torch

    out = x.clone()
    for i, q in enumerate(quality):
        if q <= 0:
            continue
        rgb = np.clip(np.rint(x[i].permute(1, 2, 0).cpu().numpy() * 255.0), 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(q)])
        dec = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
        if dec is None:  # pragma: no cover - OpenCV encodes and decodes any uint8 image
            continue
        dec = dec[..., ::-1]
        out[i] = torch.from_numpy(np.ascontiguousarray(dec)).permute(2, 0, 1).to(x) / 255.0
    return out


def draw(opts: AugmentOptions, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The per-pair (``batch``,) values of one batch: ev, contrast, saturation, gains (batch, 3),
    blur sigma, noise sigma, JPEG quality, and the highlight counts (2, batch) of each view."""
    s = opts.colour
    return {
        "ev": rng.uniform(-opts.exposure_ev, opts.exposure_ev, batch),
        "contrast": rng.uniform(1 - s, 1 + s, batch),
        "saturation": rng.uniform(1 - s, 1 + s, batch),
        "gains": rng.uniform(1 - s / 4, 1 + s / 4, (batch, 3)),
        "blur": rng.uniform(0.0, opts.blur_px, batch),
        "noise": rng.uniform(0.0, opts.noise, batch),
        "jpeg": (
            rng.integers(opts.jpeg_quality, JPEG_MAX_QUALITY + 1, batch)
            if opts.jpeg_quality
            else np.zeros(batch, np.int64)
        ),
        "highlights": rng.poisson(opts.specular, (2, batch)) if opts.specular else np.zeros((2, batch), np.int64),
        # Drawn last and only when on, so the other draws (and older runs) are unchanged.
        **(_draw_relight(opts.relight, batch, rng) if opts.relight else {}),
    }


#: Waves of a relighting field, and their spatial frequencies in cycles per frame width.
RELIGHT_WAVES = 3
RELIGHT_FREQ = (0.3, 1.2)


def _draw_relight(stops: float, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "relight_amp": rng.uniform(0.0, stops, batch),
        "relight_dir": rng.uniform(0.0, 2 * math.pi, (batch, RELIGHT_WAVES)),
        "relight_freq": rng.uniform(*RELIGHT_FREQ, (batch, RELIGHT_WAVES)),
        "relight_phase": rng.uniform(0.0, 2 * math.pi, (batch, RELIGHT_WAVES)),
    }


def relight_gain(p: dict[str, np.ndarray], i: int, height: int, width: int) -> np.ndarray:
    """(height, width) float32 gain of pair ``i``: 2 ** (amp * F), F a sum of ``RELIGHT_WAVES``
    plane waves scaled so that max |F| = 1 over the frame. What a real endoscope's light shows
    that a render's single light at the lens does not: brightness that does not fall off with
    depth alone (other light sources, reflections, the scope's own vignetting), so that a model
    cannot read depth from brightness."""
    x = (np.arange(width) + 0.5) / width
    y = (np.arange(height) + 0.5) / width  # cycles per frame width on both axes
    f = np.zeros((height, width))
    for k in range(RELIGHT_WAVES):
        c, s = math.cos(p["relight_dir"][i, k]), math.sin(p["relight_dir"][i, k])
        w = 2 * math.pi * p["relight_freq"][i, k]
        f += np.cos(w * (c * x[None, :] + s * y[:, None]) + p["relight_phase"][i, k])
    peak = np.abs(f).max()
    if peak > 0:
        f /= peak
    return (2.0 ** (p["relight_amp"][i] * f)).astype(np.float32)


def augment_pair(img1, img2, opts: AugmentOptions, rng: np.random.Generator) -> tuple[Any, Any]:
    """Degraded copies of a batch of pairs: ``img1``, ``img2`` (B, 3, H, W) float32 in [-1, 1]
    (views 1 and 2 of the same pairs) -> two new tensors of the same shape, in [-1, 1]. The
    inputs are not modified; with every strength 0 they are returned as they are."""
    import torch

    if not opts.enabled:
        return img1, img2
    batch = img1.shape[0]
    p = draw(opts, batch, rng)
    views = []
    for k, img in enumerate((img1, img2)):
        x = (img.detach().float() + 1.0) * 0.5
        if opts.relight:  # the scene's light, the same field for both eyes of a pair
            H, W = x.shape[2:]
            gain = np.stack([relight_gain(p, i, H, W) for i in range(batch)])[:, None]
            x = (x * torch.from_numpy(gain).to(x)).clamp_(0.0, 1.0)
        if opts.specular:
            x = _highlights(x, p["highlights"][k], rng)
        if opts.blur_px:
            x = torch.cat([blur(x[i : i + 1], float(p["blur"][i])) for i in range(batch)])
        if opts.exposure_ev:
            x = (x * torch.from_numpy(2.0 ** p["ev"]).to(x).view(-1, 1, 1, 1)).clamp_(0.0, 1.0)
        if opts.noise:
            sigma = torch.from_numpy(p["noise"]).to(x).view(-1, 1, 1, 1)
            z = torch.from_numpy(rng.standard_normal(x.shape, dtype=np.float32)).to(x)
            x = (x + sigma * torch.sqrt(1.0 + x) * z).clamp_(0.0, 1.0)
        if opts.colour:
            g = _gray(x)
            mean = g.mean(dim=(2, 3), keepdim=True)
            x = (x - mean) * torch.from_numpy(p["contrast"]).to(x).view(-1, 1, 1, 1) + mean
            g = _gray(x)
            x = g + (x - g) * torch.from_numpy(p["saturation"]).to(x).view(-1, 1, 1, 1)
            x = (x * torch.from_numpy(p["gains"]).to(x).view(-1, 3, 1, 1)).clamp_(0.0, 1.0)
        if opts.jpeg_quality:
            x = _jpeg(x, p["jpeg"])
        views.append((x * 2.0 - 1.0).to(img.dtype))
    return views[0], views[1]
