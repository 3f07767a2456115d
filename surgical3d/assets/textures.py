"""Procedural tissue textures: mottling, vessels, fat, blood and incision marks on the organ's
albedo, written as sRGB. Each organ type has a profile (docs/DOMAIN.md §3 albedo ranges are drawn by
the composer; the profile sets how strongly each pattern shows); a recipe can override them."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .geometry import smooth_field_cube, smooth_field_grid, smooth_field_tube


@dataclass(frozen=True)
class TextureParams:
    """Strength of each pattern, all in [0, 1]: ``mottling`` (albedo variation), ``vessels``
    (density and contrast of the vessel network), ``fat`` (fraction covered by fat streaks),
    ``blood`` (fraction covered by blood stains)."""

    mottling: float = 0.25
    vessels: float = 0.3
    fat: float = 0.0
    blood: float = 0.0


# Per organ type: (mottling, vessels, fat) defaults and the default texture size in texels.
PROFILES: dict[str, tuple[TextureParams, int]] = {
    "liver": (TextureParams(0.3, 0.15, 0.0), 256),
    "gallbladder": (TextureParams(0.2, 0.5, 0.1), 256),
    "stomach": (TextureParams(0.2, 0.45, 0.15), 256),
    "small_bowel": (TextureParams(0.2, 0.55, 0.05), 256),
    "bowel": (TextureParams(0.2, 0.55, 0.05), 256),
    "colon": (TextureParams(0.25, 0.45, 0.2), 256),
    "kidney": (TextureParams(0.25, 0.3, 0.0), 128),
    "spleen": (TextureParams(0.3, 0.2, 0.0), 128),
    "abdominal_wall": (TextureParams(0.2, 0.6, 0.12), 512),  # fat streaks: few (yellow, not orange)
    "tissue_bed": (TextureParams(0.25, 0.5, 0.15), 512),
    "fat": (TextureParams(0.35, 0.15, 0.0), 128),
    "vessel": (TextureParams(0.15, 0.0, 0.0), 64),
    "suture_pad": (TextureParams(0.1, 0.0, 0.0), 256),
}
DEFAULT_PROFILE = (TextureParams(0.25, 0.3, 0.0), 256)

FAT_RGB = np.array([0.78, 0.62, 0.37])  # linear; docs/DOMAIN.md fat range centre
BLOOD_RGB = np.array([0.22, 0.015, 0.015])
# Blood over tissue is a film the light crosses twice: each channel of the tissue below is seen
# through exp(-k t) of it, the rest of the light comes back as blood's own (body) colour. The
# optical thickness k t per channel follows haemoglobin's absorption, ~5x stronger in the green
# and blue than in the red (Jacques 2013, cited below; oxy- and deoxyhaemoglobin at 550 against
# 650 nm differ by far more, the 5x is what a film of a few hundred microns leaves after
# scattering): a thin smear tints the tissue red, a thick pool is BLOOD_RGB. ``t`` runs from 0 at
# a stain's feathered edge to ~1.6 in its core. [E]
BLOOD_ABSORPTION = np.array([0.9, 4.5, 4.0])
#: Width of a stain's feathered edge, in units of its (unit-variance) field.
BLOOD_EDGE = 0.15
VESSEL_TINT = np.array([0.7, 0.3, 0.4])


_LUT_N = 4096
_L = np.linspace(0.0, 1.0, _LUT_N)
_SRGB_LUT = (np.clip(np.where(_L <= 0.0031308, 12.92 * _L, 1.055 * _L ** (1 / 2.4) - 0.055), 0, 1) * 255 + 0.5).astype(
    np.uint8
)


def linear_to_srgb8(lin: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] → uint8 sRGB (through a 4096-entry table)."""
    idx = np.clip(lin, 0.0, 1.0) * np.float32(_LUT_N - 1)
    idx += 0.5
    return _SRGB_LUT[idx.astype(np.int32)]


def _quantile_mask(field: np.ndarray, fraction: float, softness: float) -> np.ndarray:
    """A soft mask in [0, 1] covering about ``fraction`` of the texels where ``field`` is largest."""
    if fraction <= 0:
        return np.zeros_like(field)
    thr = np.quantile(field, 1.0 - min(fraction, 1.0))
    return np.clip((field - thr) / softness + 0.5, 0.0, 1.0)


def tissue_texture(
    rng: np.random.Generator,
    albedo: tuple[float, float, float],
    size: int = 128,
    mottling: float = 0.25,
    params: TextureParams | None = None,
    layout: str = "square",
    profile: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    aspect: float = 1.0,
) -> np.ndarray:
    """(size, size, 3) uint8 sRGB texture ((size, columns, 3) for "tube", see below): ``albedo`` (linear RGB) mottled by smooth noise, with
    vessels, fat and blood as ``params`` says. ``mottling`` is used when ``params`` is None.
    ``layout``: "square" (the patterns over the whole square, for grids), "cube"
    (:func:`~surgical3d.assets.geometry.cube_sphere`'s six tiles, the patterns continuous across
    the faces' edges: no seams on blobs) or "tube" (periodic in v, for
    :func:`~surgical3d.assets.geometry.tube` with ``uv_seam``: no seam where the rings close;
    ``profile``, from :func:`~surgical3d.assets.geometry.tube_profile`, shapes the patterns like
    the tube so that its domed ends show no streaks; a tube texture has
    :func:`~surgical3d.assets.geometry.tube_columns` columns for the tube's length over its
    circumference, ``aspect`` or the profile's, so the patterns are as fine along it as round
    it). Always consumes the same draws from ``rng`` for a given size, whatever the layout."""
    grids = {"square": smooth_field_grid, "cube": smooth_field_cube, "tube": smooth_field_tube}
    if layout not in grids:
        raise ValueError(f"layout must be one of {sorted(grids)}, got {layout!r}")
    if profile is not None and layout != "tube":
        raise ValueError(f"a profile shapes 'tube' textures only, not {layout!r} ones")
    p = params or TextureParams(mottling=mottling)
    f32 = np.float32
    if aspect != 1.0 and layout != "tube":
        raise ValueError(f"an aspect shapes 'tube' textures only, not {layout!r} ones")
    grid = functools.partial(smooth_field_tube, profile=profile, aspect=aspect) if layout == "tube" else grids[layout]

    def field(n_waves, freq):
        return grid(rng, size, n_waves, freq).astype(f32)

    m = field(8, (1.0, 6.0))
    fine = field(8, (8.0, 20.0))
    shade = (0.8 * p.mottling) * m + (0.4 * p.mottling) * fine + 1
    # Vessels: two ridge networks (large and small calibre) where a smooth field crosses zero.
    lines = []
    for freq, width, weight in (((1.5, 4.0), 0.025, 1.0), ((4.0, 9.0), 0.012, 0.6)):
        ridge = field(4, freq)
        ridge *= f32(1.0 / (width * (0.5 + p.vessels)))
        np.square(ridge, out=ridge)
        np.negative(ridge, out=ridge)
        line = np.exp(ridge, out=ridge)
        line *= f32(weight * min(1.0, 1.5 * p.vessels))
        lines.append(line)
    fat = _quantile_mask(field(6, (1.5, 4.0)), p.fat, 0.15)
    blood = _blood_thickness(field(5, (1.0, 3.0)), fine, p.blood)
    # Colour channel by channel on (size, size) planes: numpy is slow on a trailing axis of 3.
    planes = []
    for c in range(3):
        lin = shade * f32(albedo[c])
        for line in lines:
            lin *= 1 - line * f32(1 - VESSEL_TINT[c])
        if p.fat > 0:
            lin += fat * (f32(FAT_RGB[c]) * (1 + 0.1 * m) - lin)
        if p.blood > 0:
            lin = _under_blood(lin, blood, fine, c)
        planes.append(linear_to_srgb8(lin))
    return np.stack(planes, axis=-1)


def _blood_thickness(field: np.ndarray, fine: np.ndarray, coverage: float) -> np.ndarray:
    """Optical thickness (0 where clean) of stains over about ``coverage`` of the texels where
    ``field + 0.2 fine`` is largest: a feathered edge ``BLOOD_EDGE`` wide, thicker inward."""
    f = field + 0.2 * fine
    if coverage <= 0:
        return np.zeros_like(f)
    excess = f - np.quantile(f, 1.0 - min(coverage, 1.0))  # the threshold of _quantile_mask
    edge = np.clip(excess / BLOOD_EDGE + 0.5, 0.0, 1.0)
    core = np.clip(excess / (4 * BLOOD_EDGE), 0.0, 1.0)
    return (edge * (0.4 + 1.2 * core) * (1 + 0.15 * fine)).astype(np.float32)


def _under_blood(lin: np.ndarray, t: np.ndarray, fine: np.ndarray, c: int) -> np.ndarray:
    """Channel ``c`` (linear) of tissue seen through blood of optical thickness ``t``."""
    T = np.exp(-np.float32(BLOOD_ABSORPTION[c]) * t)
    body = np.float32(BLOOD_RGB[c]) * (1 + 0.3 * fine)
    return lin * T + body * (1 - T)


def blood_stains(
    rng: np.random.Generator, texture: np.ndarray | None, albedo, coverage: float, size: int = 128
) -> np.ndarray:
    """``texture`` (sRGB uint8; None: a flat one of linear ``albedo``, ``size`` texels) with
    blood stains over about ``coverage`` of it, as on tissue textures (for user meshes and
    instrument shafts). Always consumes the same draws from ``rng``."""
    if texture is None:
        texture = np.broadcast_to(linear_to_srgb8(np.asarray(albedo, np.float32)), (size, size, 3))
    h, w = texture.shape[:2]
    field = smooth_field_grid(rng, max(h, w), 5, (1.0, 3.0)).astype(np.float32)[:h, :w]
    fine = smooth_field_grid(rng, max(h, w), 8, (8.0, 20.0)).astype(np.float32)[:h, :w]
    t = _blood_thickness(field, fine, coverage)
    lin = (texture.astype(np.float32) / 255.0) ** 2.2  # close enough to sRGB's curve for a stain
    return np.stack([linear_to_srgb8(_under_blood(lin[..., c], t, fine, c)) for c in range(3)], axis=-1)


def incisions(tex: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """Draw ``n`` dark incision lines (a suture-pad's cuts) onto an sRGB texture, in place."""
    import cv2

    size = tex.shape[0]
    for _ in range(n):
        cx, cy = rng.uniform(0.25, 0.75, 2) * size
        ang = rng.uniform(0, math.pi)
        half = rng.uniform(0.15, 0.3) * size
        d = np.array([math.cos(ang), math.sin(ang)]) * half
        p0 = tuple(int(x) for x in (cx - d[0], cy - d[1]))
        p1 = tuple(int(x) for x in (cx + d[0], cy + d[1]))
        cv2.line(tex, p0, p1, (90, 20, 25), max(1, size // 128), cv2.LINE_AA)
    return tex


# --------------------------------------------------------------------------------------------
# Colour and shading profiles of the renderer's procedural detail (surgical3d.synth.raster).
#
# Colours. Under a white-balanced endoscope camera, tissue colour is set by haemoglobin
# absorption (strong below 600 nm, weak in the red) over a strongly scattering, weakly absorbing
# collagen / lipid matrix: red light scatters millimetres deep and comes back, green and blue are
# absorbed near the surface (Jacques, "Optical properties of biological tissues: a review", Phys
# Med Biol 58:R37, 2013: reduced scattering ~1-2 mm^-1 at 500-700 nm for soft tissue, blood
# absorption falling by ~100x from 550 to 650 nm; liver's absorption ~5x that of peritoneum or
# bowel wall in the green, hence dark red-brown; fat: low haemoglobin, beta-carotene absorbing in
# the blue, hence yellow-white). The linear albedo ranges below are [E], chosen so that white-
# balanced renders meet the ratios measured on real laparoscopy (issue 13: peritoneum / bowel
# serosa R/G ~1.4, B/G ~1.0-1.1 on lit tissue pixels in sRGB), liver (0.45 R, ~0.1 G, B/G < 1 in
# docs/DOMAIN.md) darker and browner, fat yellow-white (docs/DOMAIN.md fat range).
TISSUE_ALBEDO: dict[str, tuple[tuple[float, float], ...]] = {
    "tissue_bed": ((0.52, 0.72), (0.19, 0.28), (0.23, 0.33)),  # parietal peritoneum: pink
    "abdominal_wall": ((0.52, 0.72), (0.19, 0.28), (0.23, 0.33)),
    "stomach": ((0.5, 0.68), (0.19, 0.27), (0.2, 0.3)),
    "small_bowel": ((0.52, 0.72), (0.2, 0.29), (0.23, 0.33)),  # serosa: pink, slightly magenta
    "bowel": ((0.52, 0.72), (0.2, 0.29), (0.23, 0.33)),
    "colon": ((0.5, 0.68), (0.2, 0.28), (0.19, 0.28)),
    "liver": ((0.26, 0.4), (0.05, 0.09), (0.04, 0.075)),  # dark red-brown
    "gallbladder": ((0.22, 0.34), (0.24, 0.36), (0.2, 0.32)),  # blue-green wall over bile
    "kidney": ((0.3, 0.44), (0.08, 0.14), (0.07, 0.12)),
    "spleen": ((0.28, 0.4), (0.06, 0.11), (0.1, 0.17)),  # purple-red capsule
    "fat": ((0.7, 0.84), (0.5, 0.64), (0.26, 0.4)),  # yellow-white
    "vessel": ((0.3, 0.5), (0.03, 0.08), (0.08, 0.25)),
}


@dataclass(frozen=True)
class ShadingProfile:
    """What the fragment shader adds to an organ type's material, evaluated per pixel in the
    object's own coordinates (so there is detail at any distance; a recipe scales the strengths
    with ``detail``, ``bump`` and ``subsurface``):

    - ``mottle``: albedo variation of multi-octave noise (fraction, ~10 mm to 0.3 mm);
    - ``vessels``: contrast of two vessel networks (ridges of noise fields: veins ~10 mm apart,
      tinted ``vessel_rgb`` (blue-purple), and red capillaries / arterioles ~1.2 mm apart);
    - ``lobules``: liver-lobule / serosa granularity (~1-2 mm cells: lobules are 1-2.5 mm across);
    - ``bump_m``: height of the macro relief (m, the lobules and folds) and ``micro_m`` of the
      micro relief (m, ~0.1-0.5 mm wavelength) that breaks the wet coat's highlight into sparkles;
    - ``scatter``: weight of the subsurface term (wrap lighting on the unperturbed normal, tinted
      ``scatter_rgb``: red travels furthest, mean free paths R 1-5 / G 0.5-2 / B 0.2-1 mm,
      docs/DOMAIN.md); ``wrap``: how far past the terminator it reaches (0-1).
    """

    mottle: float = 0.4
    vessels: float = 0.4
    lobules: float = 0.2
    bump_m: float = 8e-5
    micro_m: float = 5e-6
    scatter: float = 0.35
    wrap: float = 0.4
    vessel_rgb: tuple[float, float, float] = (0.55, 0.22, 0.42)
    scatter_rgb: tuple[float, float, float] = (1.0, 0.55, 0.5)


#: Serosa / peritoneum: fine vessel networks over a smooth wet surface.
_SEROSA = ShadingProfile()
SHADING_PROFILES: dict[str, ShadingProfile] = {
    "tissue_bed": _SEROSA,
    "abdominal_wall": ShadingProfile(mottle=0.47, vessels=0.45, lobules=0.2, bump_m=1e-4),
    "stomach": ShadingProfile(mottle=0.41, vessels=0.5, lobules=0.2),
    "small_bowel": ShadingProfile(mottle=0.34, vessels=0.55, lobules=0.15),
    "bowel": ShadingProfile(mottle=0.34, vessels=0.55, lobules=0.15),
    "colon": ShadingProfile(mottle=0.41, vessels=0.45, lobules=0.2, bump_m=1e-4),
    # Liver: a thin glossy capsule over lobules (the granular look), little visible vasculature.
    "liver": ShadingProfile(mottle=0.41, vessels=0.08, lobules=0.6, bump_m=5e-5, scatter=0.25, wrap=0.3),
    "gallbladder": ShadingProfile(mottle=0.2, vessels=0.5, lobules=0.05, scatter=0.45, wrap=0.5),
    "kidney": ShadingProfile(mottle=0.2, vessels=0.15, lobules=0.15, scatter=0.3),
    "spleen": ShadingProfile(mottle=0.27, vessels=0.1, lobules=0.25, scatter=0.3),
    # Fat: lobulated (5-10 mm lobules, strong relief), translucent, few vessels.
    "fat": ShadingProfile(
        mottle=0.34, vessels=0.2, lobules=0.4, bump_m=1.5e-4, scatter=0.6, wrap=0.6, scatter_rgb=(1.0, 0.85, 0.6)
    ),
    "vessel": ShadingProfile(mottle=0.14, vessels=0.0, lobules=0.0, bump_m=1e-5, scatter=0.4, wrap=0.5),
    "mesh": _SEROSA,  # user meshes (scanned organs): their texture, with serosa-like detail
}
#: Profile index per kind (stored in ``params``: numbers only); 0 = no procedural shading.
SHADING_INDEX: dict[str, int] = {k: i + 1 for i, k in enumerate(SHADING_PROFILES)}
SHADING_KINDS: tuple[str, ...] = tuple(SHADING_PROFILES)
