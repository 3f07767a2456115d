"""Procedural organs, tissue bed and instruments, and user meshes; deterministic from an rng.

Each generator takes ``rng`` and a relative ``scale`` and returns :class:`Part` objects: a
triangle mesh in metres (object frame, +z up, resting on z = 0 where it sits on tissue) with
per-vertex UVs, plus its material. Sizes follow DOMAIN.md §4.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import AssetError

log = logging.getLogger(__name__)


@dataclass
class Part:
    """One mesh with one material.

    vertices: (N, 3) float64 metres; faces: (F, 3) int32; uv: (N, 2) float64 in [0, 1];
    normals: (N, 3) float64 unit vertex normals.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    normals: np.ndarray
    albedo: tuple[float, float, float]
    roughness: float
    metallic: float = 0.0
    texture: np.ndarray | None = None  # (T, T, 3) uint8 sRGB, modulated by nothing (albedo baked in)


# --------------------------------------------------------------------------------------------
# Smooth random fields (sums of random sinusoids): cheap, deterministic, no extra dependency.


def smooth_field(rng: np.random.Generator, n_waves: int = 6, freq: tuple[float, float] = (1.0, 3.0)):
    """A smooth function f(p) on (N, 3) points in ~[-1, 1]^3, values in about [-1, 1]."""
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freqs = rng.uniform(freq[0], freq[1], size=n_waves)
    phases = rng.uniform(0, 2 * math.pi, size=n_waves)
    amps = rng.uniform(0.5, 1.0, size=n_waves)
    amps /= amps.sum()

    def f(p: np.ndarray) -> np.ndarray:
        return np.sin(p @ (dirs * freqs[:, None]).T * math.pi + phases) @ amps

    return f


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.maximum(norm, 1e-30)


def uv_sphere(n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed unit sphere with a UV seam column: vertices (N, 3), faces (F, 3), uv (N, 2)."""
    lat = np.linspace(0, math.pi, n_lat + 1)
    lon = np.linspace(0, 2 * math.pi, n_lon + 1)
    th, ph = np.meshgrid(lat, lon, indexing="ij")
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    uv = np.stack([ph / (2 * math.pi), 1 - th / math.pi], -1).reshape(-1, 2)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    # Pole rows produce degenerate triangles: drop those with repeated positions.
    tri = v[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return v, faces[area > 1e-12].astype(np.int32), uv


def _finish(name: str, v: np.ndarray, f: np.ndarray, uv: np.ndarray, albedo, roughness, metallic=0.0,
            texture=None) -> Part:
    return Part(name, v, f.astype(np.int32), uv, vertex_normals(v, f), tuple(albedo), roughness, metallic,
                texture)


def tissue_texture(rng: np.random.Generator, albedo: tuple[float, float, float], size: int = 128,
                   mottling: float = 0.25) -> np.ndarray:
    """(size, size, 3) uint8 sRGB texture: the albedo mottled by smooth noise, plus faint vessels."""
    u, v = np.meshgrid(np.linspace(-1, 1, size), np.linspace(-1, 1, size))
    p = np.stack([u, v, np.zeros_like(u)], -1).reshape(-1, 3)
    m = smooth_field(rng, 8, (1.0, 6.0))(p).reshape(size, size)
    vessel = np.abs(smooth_field(rng, 4, (2.0, 5.0))(p).reshape(size, size))
    lin = np.asarray(albedo)[None, None, :] * (1 + mottling * m[..., None])
    lin = lin * (1 - 0.35 * np.exp(-((vessel / 0.03) ** 2)))[..., None] * np.array([1.0, 0.7, 0.7])
    lin = np.clip(lin, 0, 1)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    return (np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Generators. Signature: (rng, scale, albedo, roughness) -> list[Part]


def blob(rng: np.random.Generator, name: str, radii_m: tuple[float, float, float], bumpiness: float,
         albedo, roughness: float, flatten_bottom: bool = True, res: tuple[int, int] = (24, 48)) -> Part:
    """A deformed ellipsoid resting on z = 0 (organ-like), closed, UV-mapped."""
    v, f, uv = uv_sphere(*res)
    field = smooth_field(rng, 6, (0.5, 1.5))
    v = v * (1 + bumpiness * field(v))[:, None]
    v = v * np.asarray(radii_m)
    if flatten_bottom:
        # Organs sag onto what they rest on: compress the lower half.
        low = v[:, 2] < 0
        v[low, 2] *= 0.35
    v[:, 2] -= v[:, 2].min()
    return _finish(name, v, f, uv, albedo, roughness, texture=tissue_texture(rng, albedo))


def gen_liver(rng, scale, albedo, roughness):
    r = np.array([0.08, 0.055, 0.028]) * scale * rng.uniform(0.9, 1.1, 3)
    return [blob(rng, "liver", tuple(r), 0.12, albedo, roughness)]


def gen_gallbladder(rng, scale, albedo, roughness):
    r = np.array([0.042, 0.02, 0.018]) * scale * rng.uniform(0.9, 1.1, 3)
    return [blob(rng, "gallbladder", tuple(r), 0.08, albedo, roughness)]


def gen_kidney(rng, scale, albedo, roughness):
    r = np.array([0.055, 0.025, 0.017]) * scale * rng.uniform(0.9, 1.1, 3)
    return [blob(rng, "kidney", tuple(r), 0.06, albedo, roughness)]


def gen_sphere(rng, scale, albedo, roughness):
    """A plain sphere of radius 1 cm × scale (calibration and tests)."""
    v, f, uv = uv_sphere(32, 64)
    v = v * 0.01 * scale
    v[:, 2] += 0.01 * scale
    return [_finish("sphere", v, f, uv, albedo, roughness)]


def gen_bowel(rng, scale, albedo, roughness, n_seg: int = 96, n_ring: int = 20):
    """A loop of small bowel: a closed tube of radius ~1.3 cm along a smooth random curve."""
    radius = 0.013 * scale * rng.uniform(0.9, 1.1)
    t = np.linspace(0, 1, n_seg)
    ang = rng.uniform(0, 2 * math.pi)
    length = 0.12 * scale
    field = smooth_field(rng, 3, (0.5, 1.2))
    base = np.stack([(t - 0.5) * length, np.zeros_like(t), np.zeros_like(t)], -1)
    wiggle = field(np.stack([t * 2 - 1, t, -t], -1)) * 0.03 * scale
    center = base + np.stack([np.zeros_like(t), wiggle, np.zeros_like(t)], -1)
    R = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]])
    center = center @ R.T
    center[:, 2] = radius * 0.8
    tang = np.gradient(center, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(tang, up)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    nrm = np.cross(side, tang)
    phi = np.linspace(0, 2 * math.pi, n_ring, endpoint=False)
    ring = np.cos(phi)[None, :, None] * side[:, None, :] + np.sin(phi)[None, :, None] * nrm[:, None, :]
    taper = np.minimum(1.0, np.minimum(t, 1 - t) * 12 + 0.15)[:, None, None]
    v = (center[:, None, :] + radius * taper * ring).reshape(-1, 3)
    idx = np.arange(n_seg * n_ring).reshape(n_seg, n_ring)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)]
    # Caps close the tube.
    caps = np.array([center[0], center[-1]])
    v = np.concatenate([v, caps])
    c0, c1 = n_seg * n_ring, n_seg * n_ring + 1
    r0, r1 = idx[0], idx[-1]
    faces.append(np.stack([np.full(n_ring, c0), np.roll(r0, -1), r0], -1))
    faces.append(np.stack([np.full(n_ring, c1), r1, np.roll(r1, -1)], -1))
    f = np.concatenate(faces)
    uv = np.concatenate([np.stack([np.repeat(t, n_ring), np.tile(phi / (2 * math.pi), n_seg)], -1),
                         [[0.0, 0.0], [1.0, 0.0]]])
    v[:, 2] -= v[:, 2].min()
    return [_finish("bowel", v, f, uv, albedo, roughness, texture=tissue_texture(rng, albedo))]


def gen_tissue_bed(rng, scale, albedo, roughness, size_m: float = 0.6, n: int = 96):
    """The peritoneal floor: a gently undulating sheet centred on the origin at z ≈ 0."""
    size = size_m * scale
    g = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(g, g)
    field = smooth_field(rng, 6, (0.8, 2.5))
    p = np.stack([x / size * 2, y / size * 2, np.zeros_like(x)], -1).reshape(-1, 3)
    z = 0.006 * field(p)
    v = np.stack([x.ravel(), y.ravel(), z], -1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    uv = np.stack([x.ravel() / size + 0.5, y.ravel() / size + 0.5], -1)
    return [_finish("tissue_bed", v, f, uv, albedo, roughness, texture=tissue_texture(rng, albedo, 256))]


def _cylinder(radius: float, z0: float, z1: float, n: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed cylinder along +z: vertices, faces, uv."""
    phi = np.linspace(0, 2 * math.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(phi), radius * np.sin(phi)], -1)
    v = np.concatenate([np.c_[ring, np.full(n, z0)], np.c_[ring, np.full(n, z1)], [[0, 0, z0], [0, 0, z1]]])
    i = np.arange(n)
    j = (i + 1) % n
    f = np.concatenate([
        np.stack([i, j, i + n], -1), np.stack([j, j + n, i + n], -1),
        np.stack([np.full(n, 2 * n), j, i], -1), np.stack([np.full(n, 2 * n + 1), i + n, j + n], -1),
    ])
    uv = np.concatenate([np.c_[phi / (2 * math.pi), np.zeros(n)], np.c_[phi / (2 * math.pi), np.ones(n)],
                         [[0.5, 0.0], [0.5, 1.0]]])
    return v, f, uv


def _box(ext: tuple[float, float, float], center: tuple[float, float, float]):
    hx, hy, hz = (e / 2 for e in ext)
    corners = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    uv = np.c_[(corners[:, 0] > 0).astype(float), (corners[:, 2] > 0).astype(float)]
    return corners + np.asarray(center), f, uv


def gen_instrument(rng, scale, albedo, roughness, jaw_deg: float | None = None):
    """A da Vinci-style grasper along +z from its tip at the origin: 8.35 mm shaft (18 cm),
    9.1 mm wrist, two 9.5 mm jaws opened by ``jaw_deg`` (drawn in 0–60°)."""
    jaw = math.radians(rng.uniform(0, 60) if jaw_deg is None else jaw_deg)
    r = 0.00835 / 2
    parts = []
    v, f, uv = _cylinder(r, 0.0095 + 0.0091, 0.0095 + 0.0091 + 0.18)
    parts.append(_finish("shaft", v, f, uv, (0.08, 0.08, 0.09), 0.5, 0.0))
    v, f, uv = _cylinder(r * 0.85, 0.0095, 0.0095 + 0.0091, 16)
    parts.append(_finish("wrist", v, f, uv, (0.55, 0.55, 0.58), 0.35, 1.0))
    for side in (-1, 1):
        v, f, uv = _box((0.0035, 0.0022, 0.0095), (0, side * 0.0011, 0.0095 / 2))
        # Rotate each jaw about the pivot at z = 9.5 mm, in the y-z plane.
        a = side * jaw / 2
        R = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        pivot = np.array([0, 0, 0.0095])
        v = (v - pivot) @ R.T + pivot
        parts.append(_finish(f"jaw{'ab'[side > 0]}", v, f, uv, (0.6, 0.6, 0.62), 0.3, 1.0))
    if scale != 1.0:
        for p in parts:
            p.vertices = p.vertices * scale
    return parts


GeneratorFn = Callable[[np.random.Generator, float, tuple[float, float, float], float], list[Part]]

GENERATORS: dict[str, GeneratorFn] = {
    "tissue_bed": gen_tissue_bed,
    "liver": gen_liver,
    "gallbladder": gen_gallbladder,
    "kidney": gen_kidney,
    "bowel": gen_bowel,
    "instrument": gen_instrument,
    "sphere": gen_sphere,
}

# Linear-RGB albedo ranges by kind (DOMAIN.md "Recommended randomisation defaults").
DEFAULT_ALBEDO: dict[str, tuple[tuple[float, float], ...]] = {
    "liver": ((0.35, 0.55), (0.08, 0.2), (0.06, 0.15)),
    "gallbladder": ((0.25, 0.4), (0.3, 0.45), (0.12, 0.22)),
    "kidney": ((0.35, 0.5), (0.1, 0.2), (0.08, 0.15)),
    "bowel": ((0.6, 0.85), (0.35, 0.55), (0.35, 0.5)),
    "tissue_bed": ((0.6, 0.85), (0.35, 0.55), (0.35, 0.5)),
    "instrument": ((0.08, 0.1), (0.08, 0.1), (0.08, 0.1)),
    "sphere": ((0.5, 0.5), (0.5, 0.5), (0.5, 0.5)),
    "mesh": ((0.6, 0.8), (0.3, 0.5), (0.3, 0.45)),
}


def load_mesh(path: str | Path, units_m: float, albedo, roughness) -> list[Part]:
    """A user mesh (OBJ / PLY / STL / GLB / OFF via trimesh) scaled to metres, resting on z = 0."""
    path = Path(path)
    if not path.is_file():
        raise AssetError(path, "mesh file not found")
    import trimesh

    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for bad files
        raise AssetError(path, f"cannot read mesh: {err}") from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise AssetError(path, "file holds no triangles")
    v = np.asarray(loaded.vertices, dtype=np.float64) * units_m
    f = np.asarray(loaded.faces, dtype=np.int32)
    uv = getattr(loaded.visual, "uv", None)
    if uv is None or len(uv) != len(v):
        span = np.ptp(v[:, :2], axis=0)
        uv = (v[:, :2] - v[:, :2].min(0)) / np.maximum(span, 1e-9)
    v = v - np.array([v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min()])
    return [_finish(path.stem, v, f, np.asarray(uv, float), albedo, roughness)]
