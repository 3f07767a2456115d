"""Endoscope artefacts on RGB only (never on depth, instances or cameras).

``apply_effects(rgb, K, params, eye, gain)`` applies, in the order light meets the sensor:
contact shading (given the eye's depth and instance ids: the crease where two surfaces meet,
see :func:`contact_shadow`), defocus, motion blur, specular bloom, smoke, vignetting, the field stop, sensor noise (its
standard deviation times the square root of the camera head's auto-exposure ``gain``: shot and
read noise amplified with the signal) and compression. Every value comes
from the sample's ``effects`` record (missing keys mean "off"); the per-eye noise comes from its
``noise_seed`` and the smoke pattern from its ``smoke_seed``, so a sample's pixels depend only
on (recipe, index). Given the eye's depth, smoke is a volume in front of the surfaces (see
:func:`smoke`). Blood and pooled fluid are not here: they are a stain in the tissue textures
(:mod:`surgical3d.assets.textures`) and a film the renderer shades
(:mod:`surgical3d.assets.fluids`), so both eyes see them on the surface.
"""

from __future__ import annotations

import math

import numpy as np

SMOKE_RGB = np.array([205.0, 200.0, 195.0], np.float32)


def _f32(img: np.ndarray) -> np.ndarray:
    return img if img.dtype == np.float32 else img.astype(np.float32)


def vignette_gain(K: np.ndarray, width: int, height: int, strength: float, offset_y: float = 0.0) -> np.ndarray:
    """(H, W) float32 gain: 1 at the principal point (moved by ``offset_y`` × H), ``1 - strength``
    at the farthest corner, a cos^4 profile of the ray angle in between."""
    u2 = (((np.arange(width) - K[0, 2]) / K[0, 0]) ** 2).astype(np.float32)
    v2 = (((np.arange(height) - K[1, 2] - offset_y * height) / K[1, 1]) ** 2).astype(np.float32)
    corner = 1.0 / (1.0 + max(u2[0], u2[-1]) + max(v2[0], v2[-1])) ** 2
    g = np.add.outer(v2 + np.float32(1.0), u2)
    np.square(g, out=g)
    np.reciprocal(g, out=g)  # cos^4 of the ray angle, f
    # 1 - s (1 - f) / (1 - corner) = a f + (1 - a) with a = s / (1 - corner)
    a = np.float32(strength / max(1.0 - corner, 1e-9))
    g *= a
    g += np.float32(1.0) - a
    return g


def vignette(rgb: np.ndarray, K: np.ndarray, strength: float, offset_y: float = 0.0) -> np.ndarray:
    """Darken towards the image corners about the principal point (moved by ``offset_y`` × H,
    a 30° scope's off-centre spot): the gain falls from 1 at the centre to ``1 - strength`` at
    the farthest corner (a cos^4-like radial profile)."""
    if strength <= 0:
        return rgb
    H, W = rgb.shape[:2]
    import cv2

    gain = vignette_gain(K, W, H, strength, offset_y)
    return cv2.multiply(_f32(rgb), cv2.cvtColor(gain, cv2.COLOR_GRAY2RGB))


def field_stop(rgb: np.ndarray, radius: float) -> np.ndarray:
    """A circular field stop: black outside a circle about the image centre of ``radius`` times
    half the image diagonal, with a 1.5 %-of-radius soft edge (the relay optics' image circle
    of an SD laparoscope inside the sensor's rectangle). ``radius`` <= 0: none."""
    if radius <= 0:
        return rgb
    import cv2

    H, W = rgb.shape[:2]
    half_diag = 0.5 * math.hypot(W, H)
    r = radius * half_diag
    edge = max(1.0, 0.015 * r)
    x2 = ((np.arange(W, dtype=np.float32) - (W - 1) / 2) ** 2)[None, :]
    y2 = ((np.arange(H, dtype=np.float32) - (H - 1) / 2) ** 2)[:, None]
    dist = np.sqrt(x2 + y2)
    mask = np.clip((np.float32(r) - dist) / np.float32(edge) + 0.5, 0.0, 1.0).astype(np.float32)
    return cv2.multiply(_f32(rgb), cv2.cvtColor(mask, cv2.COLOR_GRAY2RGB))


# Sensor noise comes from a table of the 256 mid-quantiles of N(0, 1) indexed by random bytes:
# the normal distribution quantised to 256 equally likely values (tails cut at 2.9 sigma), at a
# tenth of the cost of drawing normals, which matters at 6 million values per 1080p eye.
_NORMAL_QUANTILES: np.ndarray | None = None


def _normal_quantiles() -> np.ndarray:
    global _NORMAL_QUANTILES
    if _NORMAL_QUANTILES is None:
        from statistics import NormalDist

        inv = NormalDist().inv_cdf
        q = np.array([inv((k + 0.5) / 256) for k in range(256)], np.float64)
        _NORMAL_QUANTILES = (q / q.std()).astype(np.float32)  # unit variance after quantising
    return _NORMAL_QUANTILES


def sensor_noise(rgb: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """Additive zero-mean noise of standard deviation ``std`` × 255 (quantised Gaussian)."""
    if std <= 0:
        return rgb
    import cv2

    H, W, C = rgb.shape
    words = np.frombuffer(rng.bytes(rgb.size), np.uint8).reshape(H, W * C)
    table = (_normal_quantiles() * np.float32(std * 255.0)).reshape(1, 256)
    noise = cv2.LUT(words, table).reshape(H, W, C)
    return cv2.add(_f32(rgb), noise)


def motion_blur(rgb: np.ndarray, length_px: float, angle_deg: float) -> np.ndarray:
    """A linear blur ``length_px`` long at ``angle_deg`` (the scope moving during exposure)."""
    if length_px < 1:
        return rgb
    import cv2

    n = math.ceil(length_px) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    d = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    for t in np.linspace(-length_px / 2, length_px / 2, 4 * n):
        x, y = c + t * d
        k[round(y), round(x)] = 1.0
    k /= k.sum()
    return cv2.filter2D(_f32(rgb), -1, k, borderType=cv2.BORDER_REFLECT)


#: Contact shading works on every CONTACT_STEP-th pixel (the crease is several pixels wide
#: at 1080p; the seam is found between neighbouring samples all the same).
CONTACT_STEP = 4
#: Per channel, the share of the contact darkening (red less: light scattered inside tissue
#: comes back reddened from the crease).
CONTACT_RGB = np.array([0.75, 1.0, 1.0], np.float32)


def contact_seams(depth: np.ndarray, ids: np.ndarray, tolerance_m: float) -> np.ndarray:
    """(H, W) bool: pixels beside a 4-neighbour of another instance at a depth within
    ``tolerance_m`` of theirs (both surfaces, no background): where two surfaces meet (an
    interpenetration seam or a contact), not where one occludes another farther back."""
    z = np.asarray(depth, np.float32)
    seam = np.zeros(z.shape, bool)
    for a, b in (
        ((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
        ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
    ):
        za, zb, ia, ib = z[a], z[b], ids[a], ids[b]
        pair = (ia != ib) & (ia > 0) & (ib > 0) & (za > 0) & (zb > 0) & (np.abs(za - zb) < tolerance_m)
        seam[a] |= pair
        seam[b] |= pair
    return seam


def contact_shadow(
    rgb: np.ndarray, K: np.ndarray, depth: np.ndarray, ids: np.ndarray, strength: float, radius_m: float
) -> np.ndarray:
    """Darken where two surfaces meet (:func:`contact_seams`, within ``radius_m`` in depth):
    the ambient light a crease shuts out, so that tissue resting on (or cutting into) tissue
    shows a soft fold instead of a hard line. At a pixel whose nearest seam point is ``d`` px
    away at depth ``z_s``, the linear colour is multiplied by
    ``1 - strength * CONTACT_RGB * exp(-(d / w)^2) * exp(-|z - z_s| / radius_m)`` with
    ``w = fx * radius_m / z_s`` px (the radius seen at the seam's depth); surfaces far behind
    the seam keep their light. Evaluated on every :data:`CONTACT_STEP`-th pixel and
    interpolated (the darkening is smooth); RGB only."""
    if strength <= 0 or radius_m <= 0:
        return rgb
    import cv2

    s = CONTACT_STEP
    z = np.asarray(depth, np.float32)[::s, ::s]
    seam = contact_seams(z, ids[::s, ::s], radius_m)
    if not seam.any():
        return rgb
    # Distance to the nearest seam sample and which one it is (labels number the seam samples
    # in raster order), for the seam's depth there.
    dist, label = cv2.distanceTransformWithLabels(
        (~seam).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    z_seam = z[seam][label - 1]
    width = np.maximum(float(K[0, 0]) / s * radius_m / np.maximum(z_seam, 1e-6), 0.5)
    occ = strength * np.exp(-((dist / width) ** 2) - np.abs(z - z_seam) / radius_m) * (z > 0)
    # Only the window where it darkens by more than a code value in 1000 (most frames: a band).
    rows, cols = np.nonzero((occ > 1e-3).any(1))[0], np.nonzero((occ > 1e-3).any(0))[0]
    if not len(rows):
        return rgb
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    # sRGB-encoded pixels: a linear factor g is about g^(1 / 2.2) on the code values.
    win = occ[r0:r1, c0:c1]
    gain = cv2.pow(cv2.merge([np.maximum(1.0 - k * win, 0.0) for k in CONTACT_RGB]), 1 / 2.2)
    h, w = rgb.shape[:2]
    # Coarse sample k sits at pixel s k: pixel x of the window reads the gain at x / s (exact
    # alignment; cv2.resize would shift it by (s - 1) / 2 px), to the frame's edge at the last one.
    y0, x0 = s * r0, s * c0
    y1 = h if r1 == z.shape[0] else s * (r1 - 1) + 1
    x1 = w if c1 == z.shape[1] else s * (c1 - 1) + 1
    to_coarse = np.array([[1.0 / s, 0.0, 0.0], [0.0, 1.0 / s, 0.0]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    full = cv2.warpAffine(gain, to_coarse, (x1 - x0, y1 - y0), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    out = rgb.astype(np.float32)  # a copy, also of float32 input
    out[y0:y1, x0:x1] *= full
    return out


def defocus(rgb: np.ndarray, radius_px: float) -> np.ndarray:
    """A disk blur of ``radius_px`` (out of the depth of field)."""
    if radius_px < 0.5:
        return rgb
    import cv2

    r = math.ceil(radius_px)
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    k = np.clip(radius_px + 0.5 - np.hypot(x, y), 0, 1).astype(np.float32)
    k /= k.sum()
    return cv2.filter2D(_f32(rgb), -1, k, borderType=cv2.BORDER_REFLECT)


def specular_bloom(rgb: np.ndarray, strength: float, threshold: float = 0.9) -> np.ndarray:
    """Glow around saturated highlights: pixels brighter than ``threshold`` (fraction of 255)
    are blurred over ~1 % of the image width and added back, ``strength`` times. The glow is
    far wider than a pixel, so it is blurred at 1/8 resolution (area-averaged, so no highlight's
    energy is lost) and interpolated back."""
    if strength <= 0:
        return rgb
    import cv2

    img = _f32(rgb)
    H, W = rgb.shape[:2]
    # Highlights are found at half resolution (2x2 averages: a one-pixel glint's glow is
    # invisible anyway), then area-averaged to 1/8 for the blur.
    half = cv2.resize(img, (W // 2, H // 2), interpolation=cv2.INTER_AREA) if min(H, W) >= 64 else img
    lum: np.ndarray = cv2.cvtColor(half, cv2.COLOR_RGB2GRAY)
    t0 = threshold * 255
    if lum.max() <= t0:
        return img
    lum -= t0
    lum *= np.float32(1.0 / ((1 - threshold) * 255 + 1e-6))
    np.clip(lum, 0, 1, out=lum)
    bright = cv2.multiply(half, cv2.cvtColor(lum, cv2.COLOR_GRAY2RGB))
    f = 8 if min(H, W) >= 64 else 1
    small = cv2.resize(bright, (max(1, W // f), max(1, H // f)), interpolation=cv2.INTER_AREA) if f > 1 else bright
    glow = cv2.GaussianBlur(small, (0, 0), max(1.0, 0.01 * W) / f)
    if f > 1:
        glow = cv2.resize(glow, (W, H), interpolation=cv2.INTER_LINEAR)
    return cv2.addWeighted(img, 1.0, glow, float(strength), 0.0)


def smoke(rgb: np.ndarray, density: float, seed: int, depth: np.ndarray | None = None) -> np.ndarray:
    """Surgical smoke: a lit, uneven haze of opacity about ``density`` over the image (a low-
    frequency pattern from ``seed``, the same in both eyes). With the eye's ``depth`` (m, 0: no
    surface) the haze fills the volume in front of the surfaces: a pixel's opacity is that
    opacity at the frame's median depth, carried to its own depth by Beer-Lambert,
    ``1 - (1 - a)^(z / z_median)`` — an instrument in front stays clearer than the tissue behind
    it, and each eye's haze follows its own depth."""
    if density <= 0:
        return rgb
    import cv2

    from ..assets import smooth_field_grid

    H, W = rgb.shape[:2]
    field = smooth_field_grid(np.random.default_rng(seed), 64, 6, (0.5, 2.0)).astype(np.float32)
    alpha = np.clip(density * (0.65 + 0.35 * cv2.resize(field, (W, H), interpolation=cv2.INTER_LINEAR)), 0, 1)
    if depth is not None and np.any(depth > 0):
        z = np.asarray(depth, np.float32)
        z = np.where(z > 0, z, z.max())  # no surface: as far as the farthest one
        ratio = z / np.float32(np.median(z))
        alpha = 1 - np.power(np.maximum(1 - alpha, 1e-6), ratio, dtype=np.float32)
    img = _f32(rgb)
    level = 0.3 + 0.7 * img.mean() / 255.0  # the haze is lit by the same endoscope light
    return img * (1 - alpha[..., None]) + SMOKE_RGB * level * alpha[..., None]


def compress(rgb: np.ndarray, quality: float) -> np.ndarray:
    """A JPEG round trip at ``quality`` (block artefacts of video compression)."""
    if quality <= 0:
        return rgb
    import cv2

    img = _to_u8(np.array(rgb, np.float32) if rgb.dtype != np.uint8 else rgb)
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, round(quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        return rgb
    out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    assert out is not None  # the JPEG OpenCV just encoded
    return out[..., ::-1]


def apply_effects(
    rgb: np.ndarray,
    K: np.ndarray,
    params: dict,
    eye: int,
    gain: float = 1.0,
    depth: np.ndarray | None = None,
    ids: np.ndarray | None = None,
) -> np.ndarray:
    """All effects of ``params`` (the sample's ``effects`` record) on one eye's RGB (H, W, 3)
    uint8; ``gain``: the camera head's exposure gain (:attr:`surgical3d.synth.render.EyeRender.gain`);
    ``depth``: the eye's depth (m), which makes the smoke a volume (None: a flat haze);
    ``ids``: its instance ids, which with ``depth`` give the contact shading (None: none)."""
    g = params.get
    rng = np.random.default_rng([int(g("noise_seed", 0)), eye])
    out = rgb
    if depth is not None and ids is not None:
        out = contact_shadow(out, K, depth, ids, float(g("contact_shadow", 0.0)), float(g("contact_radius_m", 0.0)))
    out = defocus(out, float(g("defocus_px", 0.0)))
    out = motion_blur(out, float(g("motion_blur_px", 0.0)), float(g("motion_blur_angle_deg", 0.0)))
    out = specular_bloom(out, float(g("specular_bloom", 0.0)))
    out = smoke(out, float(g("smoke_density", 0.0)), int(g("smoke_seed", 0)), depth)
    out = vignette(out, K, float(g("vignetting", 0.0)), float(g("vignette_offset_y", 0.0)))
    out = field_stop(out, float(g("field_stop_radius", 0.0)))
    out = sensor_noise(out, float(g("noise_std", 0.0)) * math.sqrt(max(gain, 0.0)), rng)
    out = compress(out, float(g("compression_quality", 0.0)))
    return _to_u8(out)


def apply_effects_to_eye(eye, params: dict, index: int) -> np.ndarray:
    """:func:`apply_effects` on an :class:`surgical3d.synth.render.EyeRender` (eye ``index``, 0
    left / 1 right), with everything of it the effects use: its gain, depth and instance ids."""
    return apply_effects(eye.rgb, eye.K, params, index, gain=eye.gain, depth=eye.depth_m, ids=eye.instances)


def _to_u8(img: np.ndarray) -> np.ndarray:
    """Round and saturate to uint8 (each effect leaves float32 unclipped for the next)."""
    if img.dtype == np.uint8:
        return img
    import cv2

    return cv2.convertScaleAbs(np.maximum(img, 0, out=img if img.dtype == np.float32 else None))
