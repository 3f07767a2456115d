"""Procedural organs and tissue (sizes from docs/DOMAIN.md §4): liver with lobes, gallbladder,
stomach, small-bowel loops, colon, kidney, spleen, abdominal wall, tissue bed, fat and vessels.

Each generator is ``fn(rng, scale, albedo, roughness, opts) -> list[Part]``: closed, UV-mapped
meshes in metres (object frame, +z up, resting on z = 0), textured from the organ's profile.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .geometry import (
    GenOptions,
    Part,
    catmull_rom,
    cube_sphere,
    grid_faces,
    make_part,
    refine_along,
    relief_field,
    smooth_field,
    tube,
    tube_profile,
    uv_sphere,
)
from .textures import DEFAULT_PROFILE, PROFILES, TextureParams, tissue_texture


def texture_for(
    rng: np.random.Generator,
    kind: str,
    albedo,
    opts: GenOptions,
    layout: str = "square",
    profile=None,
    aspect: float = 1.0,
) -> np.ndarray:
    """The organ type's texture with the recipe's overrides of its profile (``layout`` "cube" for
    :func:`blob` parts, "tube" for :func:`_smooth_tube` ones; see
    :func:`~surgical3d.assets.textures.tissue_texture`)."""
    prof, size = PROFILES.get(kind, DEFAULT_PROFILE)
    params = TextureParams(
        prof.mottling if opts.mottling is None else opts.mottling,
        prof.vessels if opts.vessels is None else opts.vessels,
        prof.fat if opts.fat is None else opts.fat,
        opts.blood,
    )
    return tissue_texture(
        rng, albedo, opts.texture_size or size, params=params, layout=layout, profile=profile, aspect=aspect
    )


def _dims(rng: np.random.Generator, base_m: tuple[float, ...], scale: float, jitter: float = 0.1) -> np.ndarray:
    return np.asarray(base_m) * scale * rng.uniform(1 - jitter, 1 + jitter, len(base_m))


# Blob tessellation (see the table in geometry.py): a cube-sphere face spans a quarter turn, so
# its edges are about (pi / 2) R / res long; 2.4 mm edges (45 px at the design point, 8 cm and
# 65°) keep the silhouette sagitta of organ-scale curvature (R >= 1.5 cm) near 2 px or below,
# where the old 16-20 quads per face edge gave 5-15 px. res stays in [12, 40]: a liver is then
# 19 k triangles (4.8 k before), a whole scene ~2x the triangles of before.
BLOB_EDGE_M = 0.0024
BLOB_RES = (12, 40)


def _blob_res(radii_m) -> int:
    return int(np.clip(math.ceil(math.pi / 2 * float(np.max(radii_m)) / BLOB_EDGE_M), *BLOB_RES))


def blob(
    rng: np.random.Generator,
    name: str,
    radii_m,
    bumpiness: float,
    albedo,
    roughness: float,
    flatten_bottom: bool = True,
    res: int | None = None,
    shape=None,
    texture: np.ndarray | None = None,
    kind: str = "",
    relief: float = 1.0,
) -> Part:
    """A deformed ellipsoid resting on z = 0 (organ-like), closed, UV-mapped; a cube-sphere of
    ``res`` quads per face edge (no poles; default from the size, see ``BLOB_EDGE_M``).
    ``shape(v)`` may reshape the unit-sphere points (N, 3) before the radii are applied. The
    surface relief is multi-scale: the broad shape noise (``bumpiness``) plus two finer octaves
    (``relief`` scales them), wavelengths ~1/4 and ~1/10 of the organ."""
    v, f, uv = cube_sphere(res or _blob_res(radii_m))
    if shape is not None:
        v = shape(v)
    field = smooth_field(rng, 6, (0.5, 1.5))
    fine = relief_field(rng, ((5, 3.0, 5.0, 0.3), (7, 7.0, 12.0, 0.1)))
    v = v * (1 + bumpiness * (field(v) + relief * fine(v)))[:, None]
    v = v * np.asarray(radii_m)
    if flatten_bottom:
        # Organs sag onto what they rest on: compress the lower half.
        low = v[:, 2] < 0
        v[low, 2] *= 0.35
    v[:, 2] -= v[:, 2].min()
    if texture is None:
        texture = tissue_texture(rng, albedo, layout="cube")
    meta = {f"size_{a}_m": float(2 * r) for a, r in zip("xyz", radii_m)}
    return make_part(name, v, f, uv, albedo, roughness, texture=texture, meta=meta)


def _smooth_tube(
    center: np.ndarray, radius, ring_scale=None, n_ring_min: int = 16, n_ring_max: int = 96
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`tube` around ``center`` refined along its Catmull-Rom spline and around its rings to
    about ``BLOB_EDGE_M`` per edge (no kinks where the coarse centreline turns), the radius
    (scalar or per point) interpolated along."""
    seg = float(np.linalg.norm(np.diff(center, axis=0), axis=1).max())
    r_max = float(np.max(radius))
    # Fine enough along for the rounded ends too (a few rings over the last radius).
    k = max(1, math.ceil(seg / min(BLOB_EDGE_M, 0.8 * float(np.min(radius)))))
    n_ring = int(np.clip(math.ceil(2 * math.pi * r_max / BLOB_EDGE_M), n_ring_min, n_ring_max))
    center = catmull_rom(center, k)
    radius = refine_along(radius, k) if np.ndim(radius) else np.full(len(center), float(radius))
    # Rounded ends: within one radius of each end the section closes as a quarter circle (a dome),
    # not a flat cap whose rim would be a crease on the silhouette.
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(center, axis=0), axis=1))])
    d = np.minimum(arc, arc[-1] - arc) / np.maximum(radius, 1e-12)
    radius = radius * np.sqrt(np.clip(1 - np.clip(1 - d, 0, 1) ** 2, 0.1**2, 1))
    return tube(center, radius, n_ring, ring_scale=ring_scale, uv_seam=True)


def gen_liver(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """One closed surface shaped into lobes: a large right lobe, a thinner left lobe past a
    notch (the falciform ligament) on the sharp anterior edge, and, half the time, a caudate
    bulge underneath; wedge-shaped, under 17 cm across. A single surface, so no lobe hides
    part of another at nearly the same depth."""
    opts = opts or GenOptions()
    tex = texture_for(rng, "liver", albedo, opts, layout="cube")
    r = _dims(rng, (0.076, 0.058, 0.034), scale)
    split = rng.uniform(0.15, 0.45)  # where the left lobe begins, in unit x
    notch = rng.uniform(0.15, 0.3)
    caudate = float(rng.uniform() < 0.5)

    def lobes(v):
        v = v.copy()
        x, y = v[:, 0], v[:, 1]
        left = 0.5 * (1 + np.tanh(6 * (x - split)))
        v[:, 2] *= (1 - 0.3 * (1 + np.tanh(1.5 * y))) * (1 - 0.4 * left)  # thin anterior edge, thin left lobe
        v[:, 1] -= notch * np.exp(-(((x - split) / 0.12) ** 2)) * np.clip(y, 0, None)  # the notch
        v[:, 2] -= caudate * 0.35 * np.exp(-(((x + 0.1) / 0.25) ** 2 + ((y + 0.4) / 0.25) ** 2)) * (v[:, 2] < 0)
        return v

    p = blob(rng, "liver", r, 0.08 * opts.deformation, albedo, roughness, shape=lobes, texture=tex)
    p.meta.update({"lobes": 2.0 + caudate, "left_lobe_start": split, "notch_depth": notch})
    return [p]


def gen_gallbladder(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """A pear: 8–9 cm long, 4–5 cm across at the fundus, narrowing to the neck, slightly bent."""
    opts = opts or GenOptions()
    r = _dims(rng, (0.043, 0.027, 0.025), scale, 0.08)

    def pear(v):
        v = v.copy()
        k = 0.55 + 0.45 * (v[:, 0] + 1) / 2
        v[:, 1:] *= k[:, None]
        v[:, 2] += 0.2 * v[:, 0] ** 2
        return v

    return [
        blob(
            rng,
            "gallbladder",
            r,
            0.06 * opts.deformation,
            albedo,
            roughness,
            flatten_bottom=False,
            shape=pear,
            texture=texture_for(rng, "gallbladder", albedo, opts, layout="cube"),
        )
    ]


def gen_kidney(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """A bean 9–13 × 4–5 × 2.5–4 cm with the hilum indented on its medial side."""
    opts = opts or GenOptions()
    r = _dims(rng, (0.055, 0.024, 0.022), scale, 0.12)

    def bean(v):
        v = v.copy()
        # A smooth step (slope <= 0.6 in y, so the surface cannot fold over at the hilum).
        v[:, 1] -= 0.35 * np.exp(-((v[:, 0] / 0.45) ** 2)) * 0.5 * (1 + np.tanh((v[:, 1] + 0.2) / 0.3))
        return v

    return [
        blob(
            rng,
            "kidney",
            r,
            0.05 * opts.deformation,
            albedo,
            roughness,
            shape=bean,
            texture=texture_for(rng, "kidney", albedo, opts, layout="cube"),
        )
    ]


def gen_spleen(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """A crescent about 12 × 7 × 5 cm with a concave visceral face."""
    opts = opts or GenOptions()
    r = _dims(rng, (0.06, 0.035, 0.032), scale)

    def crescent(v):
        v = v.copy()
        v[:, 1] += 0.45 * v[:, 0] ** 2 - 0.2
        return v

    return [
        blob(
            rng,
            "spleen",
            r,
            0.07 * opts.deformation,
            albedo,
            roughness,
            shape=crescent,
            texture=texture_for(rng, "spleen", albedo, opts, layout="cube"),
        )
    ]


def gen_sphere(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """A plain sphere of radius 1 cm × scale (calibration and tests)."""
    v, f, uv = uv_sphere(32, 64)
    v = v * 0.01 * scale
    v[:, 2] += 0.01 * scale
    return [make_part("sphere", v, f, uv, albedo, roughness)]


def _rest(v: np.ndarray) -> np.ndarray:
    v[:, 2] -= v[:, 2].min()
    return v


def _tube_organ(rng, kind: str, v, f, uv, albedo, roughness, opts: GenOptions, meta: dict) -> list[Part]:
    """The one part of a tube organ (a :func:`_smooth_tube` mesh): rested on z = 0, with its
    texture shaped by the tube's own profile."""
    v = _rest(v)
    tex = texture_for(rng, kind, albedo, opts, layout="tube", profile=tube_profile(v, uv))
    return [make_part(kind, v, f, uv, albedo, roughness, texture=tex, meta=meta)]


def gen_small_bowel(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """Loops of small bowel (2.5–3 cm diameter): a meander of straight legs joined by U-turns
    whose inner radius stays positive, draped with a smooth vertical wobble."""
    opts = opts or GenOptions()
    r = 0.0135 * scale * rng.uniform(0.92, 1.1)
    n_legs = int(rng.integers(2, 5))
    leg = rng.uniform(0.05, 0.09) * scale
    bend = 1.3 * r
    pts = []
    for i in range(n_legs):
        x = i * 2 * bend
        y = np.linspace(0, leg, 24) if i % 2 == 0 else np.linspace(leg, 0, 24)
        pts.append(np.c_[np.full(24, x), y, np.zeros(24)])
        if i < n_legs - 1:
            a = np.linspace(math.pi, 0, 14)[1:-1] if i % 2 == 0 else np.linspace(math.pi, 2 * math.pi, 14)[1:-1]
            yc = leg if i % 2 == 0 else 0.0
            pts.append(np.c_[x + bend + bend * np.cos(a), yc + bend * np.sin(a), np.zeros(12)])
    center = np.concatenate(pts)
    field = smooth_field(rng, 3, (0.5, 1.5))
    span = max(leg, 2 * bend * n_legs)
    center[:, 2] = r * 0.85 + 0.25 * r * opts.deformation * field(center / span * 2)
    center[:, :2] -= center[:, :2].mean(0)
    v, f, uv = _smooth_tube(center, r, n_ring_min=24)
    meta = {
        "radius_m": r,
        "length_m": float(np.linalg.norm(np.diff(center, axis=0), axis=1).sum()),
        "legs": float(n_legs),
    }
    return _tube_organ(rng, "small_bowel", v, f, uv, albedo, roughness, opts, meta)


def gen_colon(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """A colon segment (5–7 cm diameter) along a gentle arc, with haustral pouches and three
    taeniae grooves."""
    opts = opts or GenOptions()
    r = 0.03 * scale * rng.uniform(0.85, 1.15)
    length = rng.uniform(0.18, 0.28) * scale
    bend = rng.uniform(-0.5, 0.5)
    t = np.linspace(-0.5, 0.5, 48)
    center = np.c_[t * length, bend * length * (t**2 - 0.25), np.full_like(t, r * 0.9)]
    pitch = rng.uniform(0.025, 0.04) * scale
    amp = 0.1 * opts.deformation

    def haustra(tt, phi):
        s = (tt - 0.5) * length
        return (
            (1 + amp * np.abs(np.sin(math.pi * s / pitch)))
            * (1 - 0.06 * np.cos(3 * phi))
            * np.minimum(1.0, 0.5 + 6 * np.minimum(tt, 1 - tt))
        )

    v, f, uv = _smooth_tube(center, r, ring_scale=haustra, n_ring_min=40)
    meta = {"radius_m": r, "length_m": length, "haustra_pitch_m": pitch}
    return _tube_organ(rng, "colon", v, f, uv, albedo, roughness, opts, meta)


def gen_stomach(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """A J-shaped stomach lying on its side: a tube along a ~200° arc whose radius shrinks from
    the fundus (4–5 cm) to the pylorus (~2 cm); greater curvature 25–30 cm."""
    opts = opts or GenOptions()
    arc = math.radians(rng.uniform(170, 210))
    rc = rng.uniform(0.04, 0.05) * scale
    r0, r1 = rng.uniform(0.04, 0.05) * scale, rng.uniform(0.018, 0.024) * scale
    a = np.linspace(0, arc, 40)
    center = np.c_[rc * np.cos(a), rc * np.sin(a), np.zeros_like(a)]
    radius = r0 + (r1 - r0) * (a / arc) ** 0.8
    field = smooth_field(rng, 4, (0.5, 1.5))
    center[:, 2] = radius * 0.7 + 0.1 * r0 * opts.deformation * field(center / rc)
    v, f, uv = _smooth_tube(
        center, radius, n_ring_min=40, ring_scale=lambda tt, phi: 1 - 0.25 * (np.sin(phi) < 0) * np.sin(phi) ** 2
    )
    v[:, :2] -= center[:, :2].mean(0)
    meta = {"greater_curvature_m": float((rc + r0 * 0.8) * arc), "fundus_radius_m": r0}
    return _tube_organ(rng, "stomach", v, f, uv, albedo, roughness, opts, meta)


def gen_fat(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """A cluster of 3–7 soft flattened fat lobules (1–2.5 cm) in a 6 cm patch."""
    opts = opts or GenOptions()
    tex = texture_for(rng, "fat", albedo, opts, layout="cube")
    n = int(rng.integers(3, 8))
    parts = []
    for i in range(n):
        r = _dims(rng, (0.018, 0.015, 0.009), scale, 0.35)
        p = blob(rng, f"lobule{i}", r, 0.15 * opts.deformation, albedo, roughness, texture=tex, relief=0.5)
        p.vertices[:, :2] += rng.uniform(-0.03, 0.03, 2) * scale
        parts.append(p)
    parts[0].meta["lobules"] = float(n)
    return parts


#: Length over circumference that a vessel's texture is made for (see gen_vessel).
VESSEL_TEXTURE_ASPECT = 4.0


def gen_vessel(rng, scale, albedo, roughness, opts: GenOptions | None = None):
    """A vessel (3–6 mm radius, 10–15 cm) lying on the tissue along a smooth curve, with one to
    three thinner branches."""
    opts = opts or GenOptions()
    # Drawn before the vessel's size (the draws keep their order): its length over its
    # circumference, 10-15 cm over 19-38 mm, is 2.6-8; the trunk's typical 4.4 rounds to 4.
    tex = texture_for(rng, "vessel", albedo, opts, layout="tube", aspect=VESSEL_TEXTURE_ASPECT)
    r = rng.uniform(0.003, 0.006) * scale
    length = rng.uniform(0.1, 0.15) * scale
    field = smooth_field(rng, 3, (0.5, 1.2))
    t = np.linspace(-0.5, 0.5, 40)
    center = np.c_[t * length, 0.15 * length * field(np.c_[t, t, t]) * opts.deformation, np.full_like(t, r * 0.8)]
    parts = [
        make_part(
            "trunk",
            *_smooth_tube(center, r * (1 - 0.3 * (t + 0.5)), n_ring_min=20),
            albedo,
            roughness,
            texture=tex,
            meta={"radius_m": r, "length_m": length},
        )
    ]
    n_br = int(rng.integers(1, 4))
    for b in range(n_br):
        k = int(rng.integers(8, 32))
        ang = rng.uniform(0.4, 1.0) * rng.choice([-1, 1])
        tang = center[k + 1, :2] - center[k - 1, :2]
        base = math.atan2(tang[1], tang[0]) + ang
        s = np.linspace(0, rng.uniform(0.3, 0.5) * length, 16)
        rb = r * rng.uniform(0.4, 0.65)
        br = np.c_[center[k, 0] + s * math.cos(base), center[k, 1] + s * math.sin(base), np.full_like(s, rb * 0.8)]
        parts.append(
            make_part(
                f"branch{b}",
                *_smooth_tube(br, rb * (1 - 0.4 * s / s[-1]), n_ring_min=16),
                albedo,
                roughness,
                texture=tex,
            )
        )
    parts[0].meta["branches"] = float(n_br)
    return parts


def gen_tissue_bed(rng, scale, albedo, roughness, opts: GenOptions | None = None, size_m: float = 0.6, n: int = 96):
    """The peritoneal floor: a gently undulating sheet centred on the origin at z ≈ 0."""
    opts = opts or GenOptions()
    size = size_m * scale
    g = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(g, g)
    field = smooth_field(rng, 6, (0.8, 2.5))
    p = np.stack([x / size * 2, y / size * 2, np.zeros_like(x)], -1).reshape(-1, 3)
    z = 0.006 * opts.deformation * field(p)
    v = np.stack([x.ravel(), y.ravel(), z], -1)
    uv = np.stack([x.ravel() / size + 0.5, y.ravel() / size + 0.5], -1)
    return [
        make_part(
            "tissue_bed",
            v,
            grid_faces(n, n),
            uv,
            albedo,
            roughness,
            texture=texture_for(rng, "tissue_bed", albedo, opts),
            role="floor",
        )
    ]


def gen_abdominal_wall(rng, scale, albedo, roughness, opts: GenOptions | None = None, n: int = 48):
    """The insufflated abdominal wall: a dome (spherical cap) 20–26 cm above the floor spanning
    60 cm, facing down into the peritoneal cavity, with muscle folds. A sheet the camera stays
    below (``role = "ceiling"``)."""
    opts = opts or GenOptions()
    height = rng.uniform(0.2, 0.26) * scale
    half = 0.3 * scale
    R = (half**2 + height**2) / (2 * height)  # sphere through the rim (z = 0) and the apex
    g = np.linspace(-half, half, n)
    x, y = np.meshgrid(g, g)
    rho2 = np.minimum(x**2 + y**2, half**2)
    field = smooth_field(rng, 6, (1.0, 3.0))
    p = np.stack([x / half, y / half, np.zeros_like(x)], -1).reshape(-1, 3)
    z = (np.sqrt(R**2 - rho2) - (R - height)).ravel() + 0.008 * scale * opts.deformation * field(p)
    v = np.stack([x.ravel(), y.ravel(), z], -1)
    f = grid_faces(n, n)[:, ::-1]  # normals point down, into the cavity
    uv = np.stack([x.ravel() / (2 * half) + 0.5, y.ravel() / (2 * half) + 0.5], -1)
    return [
        make_part(
            "abdominal_wall",
            v,
            f,
            uv,
            albedo,
            roughness,
            role="ceiling",
            texture=texture_for(rng, "abdominal_wall", albedo, opts),
            meta={"height_m": height},
        )
    ]


ORGANS: dict[str, Callable[..., list[Part]]] = {
    "tissue_bed": gen_tissue_bed,
    "abdominal_wall": gen_abdominal_wall,
    "liver": gen_liver,
    "gallbladder": gen_gallbladder,
    "stomach": gen_stomach,
    "small_bowel": gen_small_bowel,
    "bowel": gen_small_bowel,  # the quickstart's name for small bowel
    "colon": gen_colon,
    "kidney": gen_kidney,
    "spleen": gen_spleen,
    "fat": gen_fat,
    "vessel": gen_vessel,
    "sphere": gen_sphere,
}

# Linear-RGB albedo ranges by kind (docs/DOMAIN.md "Recommended randomisation defaults"; [E] for the
# organs it does not list).
ORGAN_ALBEDO: dict[str, tuple[tuple[float, float], ...]] = {
    "liver": ((0.35, 0.55), (0.08, 0.2), (0.06, 0.15)),
    "gallbladder": ((0.25, 0.4), (0.3, 0.45), (0.12, 0.22)),
    "stomach": ((0.6, 0.8), (0.35, 0.5), (0.35, 0.48)),
    "small_bowel": ((0.6, 0.85), (0.35, 0.55), (0.35, 0.5)),
    "bowel": ((0.6, 0.85), (0.35, 0.55), (0.35, 0.5)),
    "colon": ((0.6, 0.8), (0.38, 0.55), (0.32, 0.45)),
    "kidney": ((0.35, 0.5), (0.1, 0.2), (0.08, 0.15)),
    "spleen": ((0.3, 0.45), (0.06, 0.14), (0.1, 0.2)),
    "abdominal_wall": ((0.6, 0.85), (0.35, 0.55), (0.35, 0.5)),
    "tissue_bed": ((0.6, 0.85), (0.35, 0.55), (0.35, 0.5)),
    "fat": ((0.7, 0.85), (0.55, 0.7), (0.3, 0.45)),
    "vessel": ((0.3, 0.55), (0.03, 0.1), (0.05, 0.25)),
    "sphere": ((0.5, 0.5), (0.5, 0.5), (0.5, 0.5)),
}
