"""Mesh building blocks for the procedural assets: the Part record, smooth random fields,
normals, and closed UV-mapped primitives (sphere, tube, cylinder, box, tapered beam)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np


@dataclass
class Part:
    """One mesh with one material.

    vertices: (N, 3) float64 metres; faces: (F, 3) int32; uv: (N, 2) float64 in [0, 1];
    normals: (N, 3) float64 unit vertex normals. ``meta`` holds the shape values the generator
    drew (numbers, recorded in the sample's ``params``) and ``role`` says how the composer
    treats it: ``solid`` (closed), ``floor`` (a sheet the camera stays above) or ``ceiling``
    (a sheet the camera stays below).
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
    meta: dict[str, Any] = field(default_factory=dict)
    role: str = "solid"
    clearcoat: float = 0.0  # weight of the wet clear-coat lobe
    clearcoat_roughness: float = 0.01
    ior: float = 1.5  # dielectric F0 = ((ior - 1) / (ior + 1))^2
    # Pooled fluid (surgical3d.assets.fluids): per-vertex film weight (N,) in [0, 1] or None, and
    # the film's linear colour and opacity (RGBA: clear irrigation (1, 1, 1, 0) to blood).
    film: np.ndarray | None = None
    film_color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 0.0)


def _waves(rng: np.random.Generator, n_waves: int, freq: tuple[float, float]):
    """The random sinusoids of a smooth field: unit directions (n, 3), frequencies, phases and
    amplitudes summing to 1 (always the same draws from ``rng``)."""
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freqs = rng.uniform(freq[0], freq[1], size=n_waves)
    phases = rng.uniform(0, 2 * math.pi, size=n_waves)
    amps = rng.uniform(0.5, 1.0, size=n_waves)
    return dirs, freqs, phases, amps / amps.sum()


def smooth_field(
    rng: np.random.Generator, n_waves: int = 6, freq: tuple[float, float] = (1.0, 3.0)
) -> Callable[[np.ndarray], np.ndarray]:
    """A smooth function f(p) on (N, 3) points in ~[-1, 1]^3, values in about [-1, 1]."""
    dirs, freqs, phases, amps = _waves(rng, n_waves, freq)

    def f(p: np.ndarray) -> np.ndarray:
        return np.sin(p @ (dirs * freqs[:, None]).T * math.pi + phases) @ amps

    return f


def smooth_field_grid(
    rng: np.random.Generator, size: int, n_waves: int = 6, freq: tuple[float, float] = (1.0, 3.0)
) -> np.ndarray:
    """:func:`smooth_field` (same draws from ``rng``) evaluated on the (size, size) grid of
    points (u, v, 0), u along columns and v along rows in [-1, 1]; separable, so O(size²)."""
    dirs, freqs, phases, amps = _waves(rng, n_waves, freq)
    g = np.linspace(-1.0, 1.0, size)
    ku = dirs[:, 0] * freqs * math.pi
    kv = dirs[:, 1] * freqs * math.pi
    A = g[None, :] * ku[:, None] + phases[:, None]  # (waves, size) over columns
    B = g[None, :] * kv[:, None]  # over rows
    return _separable_sum(A, B, amps)


def _separable_sum(A: np.ndarray, B: np.ndarray, amps: np.ndarray) -> np.ndarray:
    """(rows, cols) sum over waves w of amps[w] sin(A[w, col] + B[w, row]), for phases that are
    a function of the column plus one of the row: sin(A + B) = sin A cos B + cos A sin B, one
    (rows, 2 waves) x (2 waves, cols) product. einsum, not matmul: OpenBLAS splits a product
    this size over its threads, and with the other cores busy (llvmpipe, the encoder thread,
    other workers) each call then waits ~15 ms for them; einsum's single-threaded loop takes
    0.5 ms at 256 (a sample draws ~34 of these fields)."""
    left = np.ascontiguousarray(np.concatenate([np.cos(B), np.sin(B)]).T * np.concatenate([amps, amps]))
    return np.einsum("iw,wj->ij", left, np.concatenate([np.sin(A), np.cos(A)]))


def relief_field(
    rng: np.random.Generator, octaves: tuple[tuple[int, float, float, float], ...]
) -> Callable[[np.ndarray], np.ndarray]:
    """Multi-scale relief: the sum of :func:`smooth_field` octaves ``(n_waves, f_lo, f_hi, amp)``
    (each drawn from ``rng`` in order), values in about [-sum(amp), sum(amp)]."""
    fields = [(smooth_field(rng, n, (lo, hi)), amp) for n, lo, hi, amp in octaves]

    def f(p: np.ndarray) -> np.ndarray:
        return sum((amp * g(p) for g, amp in fields), np.zeros(len(p)))

    return f


# Tessellation for 1080p (issue 13). A mesh edge of length L at z-depth z spans L * fx / z pixels,
# fx = (W / 2) / tan(HFOV / 2); at W = 1920: HFOV 55° -> fx = 960 / tan(27.5°) = 1844 px,
# 65° -> 1507 px, 75° -> 1251 px. The edge length for 8 px is then
#                z = 4 cm    8 cm    12 cm
#     HFOV 55°    0.17 mm  0.35 mm  0.52 mm
#     HFOV 65°    0.21 mm  0.42 mm  0.64 mm
#     HFOV 75°    0.26 mm  0.51 mm  0.77 mm
# Uniform edges that short cost 4 A / L^2 triangles: 0.9 M for a liver (A ~ 0.04 m^2) at 0.42 mm,
# 20x the whole scene of today; measured on this machine (2 shared cores, llvmpipe) every 100 k
# triangles add ~0.5 s of raster and ~1 s of sampling per 1080p pair, against ~3 s per pair in all.
# What makes a facet visible on a silhouette is not its length but the chord's deviation from the
# curved outline, the sagitta s = L^2 / (8 R) = L * theta / 8 (theta: the turn of the normal
# along the edge): a 40 px edge on a 2000 px radius is 0.1 px off the curve. So the generators
# size their tessellation by the sagitta at the design point (z = 8 cm, the middle of the 4–12 cm
# working range, HFOV 65° at 1920 px), with a triangle budget per part, and edge_px / sagitta_px
# measure both figures on a mesh (tests/assets).
DESIGN_WIDTH_PX = 1920
DESIGN_HFOV_DEG = 65.0
DESIGN_DISTANCE_M = 0.08


def px_per_metre(
    distance_m: float = DESIGN_DISTANCE_M, hfov_deg: float = DESIGN_HFOV_DEG, width_px: int = DESIGN_WIDTH_PX
) -> float:
    """Pixels spanned by one metre square to the optical axis at z-depth ``distance_m``."""
    return (width_px / 2) / math.tan(math.radians(hfov_deg) / 2) / distance_m


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges of a triangle mesh."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1).astype(np.int64)
    # One int64 key per edge: a 1-D unique is ~10x faster than np.unique(axis=0), same order.
    n = int(e.max(initial=0)) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def edge_px(vertices: np.ndarray, faces: np.ndarray, **design) -> np.ndarray:
    """(E,) on-screen length in pixels of every edge seen square-on at the design point
    (``distance_m``, ``hfov_deg``, ``width_px`` override it)."""
    e = mesh_edges(faces)
    return np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1) * px_per_metre(**design)


def sagitta_px(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, **design) -> np.ndarray:
    """(E,) the silhouette facet error of every edge in pixels at the design point: L * theta / 8,
    the distance between the straight edge and the smooth curve its end normals describe."""
    e = mesh_edges(faces)
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    theta = np.arccos(np.clip(np.einsum("ij,ij->i", normals[e[:, 0]], normals[e[:, 1]]), -1.0, 1.0))
    return length * theta / 8 * px_per_metre(**design)


def catmull_rom(points: np.ndarray, k: int) -> np.ndarray:
    """The polyline (N, 3) refined ``k`` times per segment along its Catmull-Rom spline (passes
    through every point; the ends are extended linearly), (k (N - 1) + 1, 3). Point i of the input
    is point k i of the output, so a parameter uniform in the input index stays uniform."""
    if k <= 1 or len(points) < 2:
        return points
    p = np.concatenate([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])
    t = (np.arange(k) / k)[:, None, None]
    p0, p1, p2, p3 = p[:-3][None], p[1:-2][None], p[2:-1][None], p[3:][None]
    seg = 0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (3 * p1 - p0 - 3 * p2 + p3) * t**3)
    return np.concatenate([seg.transpose(1, 0, 2).reshape(-1, 3), points[-1:]])


def refine_along(values: np.ndarray, k: int) -> np.ndarray:
    """Per-point values (N,) linearly interpolated onto :func:`catmull_rom`'s refined points."""
    values = np.asarray(values, float)
    if k <= 1 or values.ndim == 0:
        return values
    return np.interp(np.arange(k * (len(values) - 1) + 1) / k, np.arange(len(values)), values)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    idx = faces.ravel()
    n = len(vertices)
    vn = np.stack([np.bincount(idx, np.repeat(fn[:, c], 3), minlength=n) for c in range(3)], axis=1)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.maximum(norm, 1e-30)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas."""
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def drop_degenerate(vertices: np.ndarray, faces: np.ndarray, min_area: float = 1e-14) -> np.ndarray:
    """``faces`` without the triangles whose area is below ``min_area`` (m²)."""
    return faces[face_areas(vertices, faces) > min_area]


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
    return v, drop_degenerate(v, faces, 1e-12).astype(np.int32), uv


#: The texture layout of :func:`cube_sphere`: face k fills tile (k % 3, k // 3) of a 3 x 2 grid of
#: tiles (columns along u, rows along v), inset by ``CUBE_INSET`` of the tile on each side so
#: that bilinear filtering stays inside the face's tile.
CUBE_TILES = (3, 2)
CUBE_INSET = 0.01


def cube_face_axes(k: int) -> tuple[int, float, int, int]:
    """Face ``k`` (0-5) of :func:`cube_sphere`: (axis it is normal to, its sign, the axis along
    texture u, the axis along texture v)."""
    axis, sign = k // 2, (-1.0, 1.0)[k % 2]
    u_ax, v_ax = [i for i in range(3) if i != axis]
    return axis, sign, u_ax, v_ax


def cube_sphere(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed unit sphere without poles: the six faces of a cube, ``n`` x ``n`` quads each,
    pushed onto the sphere with the equal-angle map (near-uniform triangles). Each face has its
    own vertices and its own tile of the texture (``CUBE_TILES``; the equal-angle parameter
    linear in u and v); vertices (N, 3), faces, uv. :func:`smooth_field_cube` fills such a
    texture without seams at the faces' edges."""
    g = np.tan(np.linspace(-math.pi / 4, math.pi / 4, n + 1))
    a, b = np.meshgrid(g, g, indexing="ij")
    nu, nv = CUBE_TILES
    verts, faces, uvs = [], [], []
    for k in range(6):
        axis, sign, u_ax, v_ax = cube_face_axes(k)
        p: np.ndarray = np.zeros((n + 1, n + 1, 3))
        p[..., axis], p[..., u_ax], p[..., v_ax] = sign, a, b
        p = p.reshape(-1, 3)
        f = grid_faces(n + 1, n + 1)
        if np.cross(np.eye(3)[v_ax], np.eye(3)[u_ax])[axis] * sign < 0:
            f = f[:, ::-1]
        s = np.arctan(a) / (math.pi / 2) + 0.5  # the equal-angle parameter in [0, 1]
        t = np.arctan(b) / (math.pi / 2) + 0.5
        inner = 1 - 2 * CUBE_INSET
        uv = np.stack([(k % nu + s * inner + CUBE_INSET) / nu, (k // nu + t * inner + CUBE_INSET) / nv], -1)
        faces.append(f + len(p) * k)
        verts.append(p / np.linalg.norm(p, axis=1, keepdims=True))
        uvs.append(uv.reshape(-1, 2))
    return np.concatenate(verts), np.concatenate(faces).astype(np.int32), np.concatenate(uvs)


#: The unit-sphere points are scaled by this before a field is evaluated on them
#: (:func:`smooth_field_cube`), so that a blob shows its patterns at about the size a square
#: texture's [-1, 1] gives them on a sheet.
CUBE_FIELD_SCALE = 0.65


@functools.lru_cache(maxsize=4)
def _cube_texel_points(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y and z (size * size,) float32 of the unit-sphere point of each texel centre of a
    (size, size) texture of :func:`cube_sphere`, rows first (row 0 at v = 1): tile -> face,
    (u, v) -> equal-angle parameters -> cube point -> normalised, as the mesh's vertices are.
    Read-only."""
    nu, nv = CUBE_TILES
    u = (np.arange(size) + 0.5) / size  # of each texel column
    v = 1 - (np.arange(size) + 0.5) / size  # of each texel row
    col_tile = np.minimum((u * nu).astype(np.int64), nu - 1)
    row_tile = np.minimum((v * nv).astype(np.int64), nv - 1)
    inner = 1 - 2 * CUBE_INSET
    out = np.empty((size, size, 3))
    for k in range(6):
        axis, sign, u_ax, v_ax = cube_face_axes(k)
        ci, ri = np.flatnonzero(col_tile == k % nu), np.flatnonzero(row_tile == k // nu)
        s = (u[ci] * nu - k % nu - CUBE_INSET) / inner  # the equal-angle parameters, as in cube_sphere
        t = (v[ri] * nv - k // nu - CUBE_INSET) / inner
        a, b = np.meshgrid(np.tan((s - 0.5) * math.pi / 2), np.tan((t - 0.5) * math.pi / 2))
        p = np.empty((*a.shape, 3))
        p[..., axis], p[..., u_ax], p[..., v_ax] = sign, a, b
        out[ri[0] : ri[-1] + 1, ci[0] : ci[-1] + 1] = p / np.linalg.norm(p, axis=-1, keepdims=True)
    xyz = tuple(np.ascontiguousarray(out[..., c].ravel(), np.float32) for c in range(3))
    for c in xyz:
        c.flags.writeable = False
    return xyz[0], xyz[1], xyz[2]


def smooth_field_cube(
    rng: np.random.Generator, size: int, n_waves: int = 6, freq: tuple[float, float] = (1.0, 3.0)
) -> np.ndarray:
    """:func:`smooth_field` (same draws from ``rng``) on the (size, size) texture of a
    :func:`cube_sphere` (row 0 at v = 1), in float32: each texel holds the field at the
    unit-sphere point its uv maps to (times ``CUBE_FIELD_SCALE``). The sphere is smooth where the
    cube faces meet, so a texture built from such fields has neither seams nor kinks along the
    faces' edges."""
    dirs, freqs, phases, amps = _waves(rng, n_waves, freq)
    k = dirs * (freqs * math.pi * CUBE_FIELD_SCALE)[:, None]
    x, y, z = _cube_texel_points(size)
    out = np.zeros(size * size, np.float32)
    f32 = np.float32
    for w in range(n_waves):  # wave by wave on contiguous float32 vectors: ~10x a (N, 3) @ (3, W)
        t = x * f32(k[w, 0])
        t += y * f32(k[w, 1])
        t += z * f32(k[w, 2])
        t += f32(phases[w])
        np.sin(t, out=t)
        t *= f32(amps[w])
        out += t
    return out.reshape(size, size)


#: Radius of the circle a tube texture's v runs round (:func:`smooth_field_tube`): 1 / pi, so
#: the circumference spans 2 units of the field, as a square texture's [-1, 1] does.
TUBE_FIELD_RADIUS = 1 / math.pi
#: Most texture columns (along a tube) per row (round it): a tube ``aspect`` times longer than
#: its circumference gets ``round(aspect)`` times the columns, up to this, so its texels are
#: about square on the surface (a 40 cm bowel of 8 cm circumference: 5, capped at 4).
TUBE_MAX_ASPECT = 4


def tube_columns(size: int, aspect: float) -> int:
    """Columns of a tube texture of ``size`` rows whose length is ``aspect`` circumferences."""
    return size * int(np.clip(round(aspect), 1, TUBE_MAX_ASPECT))


def smooth_field_tube(
    rng: np.random.Generator,
    size: int,
    n_waves: int = 6,
    freq: tuple[float, float] = (1.0, 3.0),
    profile: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    aspect: float = 1.0,
) -> np.ndarray:
    """:func:`smooth_field` (same draws from ``rng``) on the (size, columns) texture of a
    :func:`tube` with ``uv_seam`` (row 0 at v = 1; ``columns`` = :func:`tube_columns`): each
    texel holds the field at the point (x, rho cos 2 pi v, rho sin 2 pi v) of a surface of
    revolution, so the texture is periodic in v: no seam where the rings close. Without
    ``profile`` a cylinder ``aspect`` circumferences long: x in [-aspect, aspect] along the
    columns (u) and rho ``TUBE_FIELD_RADIUS`` (the circumference 2 units: the pattern is as
    fine along the tube as round it; separable, like :func:`smooth_field_grid`); ``profile``
    (:func:`tube_profile`: per ring its u, x by arc length in the same units, and its radius over
    the largest) shapes it like the tube itself, so that where the tube closes in a dome the
    field closes too and shows no streaks converging on the apex, and sets the aspect."""
    dirs, freqs, phases, amps = _waves(rng, n_waves, freq)
    theta = 2 * math.pi * (1 - (np.arange(size) + 0.5) / size)  # 2 pi v of each texel row
    kf = freqs * math.pi
    if profile is not None:
        aspect = float(np.max(np.abs(profile[1])))
    cols = tube_columns(size, aspect)
    if profile is None:
        g = np.linspace(-aspect, aspect, cols)
        A = g[None, :] * (dirs[:, 0] * kf)[:, None] + phases[:, None]  # (waves, cols) over columns
        B = (np.cos(theta)[None, :] * dirs[:, 1, None] + np.sin(theta)[None, :] * dirs[:, 2, None]) * (
            kf * TUBE_FIELD_RADIUS
        )[:, None]  # over rows
        return _separable_sum(A, B, amps)
    u_ring, x_ring, rho_ring = profile
    u = (np.arange(cols) + 0.5) / cols  # of each texel column
    x = np.interp(u, u_ring, x_ring)
    rho = np.interp(u, u_ring, rho_ring) * TUBE_FIELD_RADIUS
    f32 = np.float32
    cos_t, sin_t = np.cos(theta).astype(f32)[:, None], np.sin(theta).astype(f32)[:, None]
    out = np.zeros((size, cols), f32)
    for w in range(n_waves):  # not separable: rho depends on u
        along = (kf[w] * dirs[w, 0] * x + phases[w]).astype(f32)[None, :]
        t = (cos_t * f32(dirs[w, 1]) + sin_t * f32(dirs[w, 2])) * (kf[w] * rho).astype(f32)[None, :]
        t += along
        np.sin(t, out=t)
        t *= f32(amps[w])
        out += t
    return out


def tube_profile(vertices: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`smooth_field_tube` needs of a :func:`tube` mesh: per ring (vertices sharing
    one u), its u, its centre's arc length along the tube mapped to [-a, a] with a = length /
    largest circumference (the field's units: a circumference spans 2), and its radius (the
    largest distance of its vertices from their mean) over the largest. The seam vertices (v = 1,
    repeating the first of their ring) are left out of the means."""
    u_ring, inv = np.unique(uv[:, 0], return_inverse=True)
    inv = inv.ravel()
    own = uv[:, 1] < 1.0
    count = np.bincount(inv[own], minlength=len(u_ring))
    centre = np.stack([np.bincount(inv[own], vertices[own, k], len(u_ring)) / count for k in range(3)], 1)
    radius = np.zeros(len(u_ring))
    np.maximum.at(radius, inv, np.linalg.norm(vertices - centre[inv], axis=1))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))])
    r_max = max(radius.max(), 1e-12)
    aspect = arc[-1] / (2 * math.pi * r_max)
    return u_ring, (2 * arc / max(arc[-1], 1e-12) - 1) * aspect, radius / r_max


def weld(vertices: np.ndarray, decimals: int = 10) -> tuple[np.ndarray, np.ndarray] | None:
    """Coincident vertices (UV seams) merged: the unique vertices (U, 3) and each vertex's index
    into them (N,); None when no two coincide."""
    key = np.round(vertices, decimals)
    order = np.lexsort(key.T[::-1])
    ks = key[order]
    new = np.ones(len(ks), bool)
    new[1:] = np.any(ks[1:] != ks[:-1], axis=1)
    if new.all():
        return None
    inv = np.empty(len(ks), np.int64)
    inv[order] = np.cumsum(new) - 1
    return ks[new], inv


def welded_normals(vertices: np.ndarray, faces: np.ndarray, decimals: int = 10) -> np.ndarray:
    """Vertex normals with coincident vertices (UV seams) sharing one normal, so seams do not
    show in the shading."""
    welded = weld(vertices, decimals)
    if welded is None:
        return vertex_normals(vertices, faces)
    unique, inv = welded
    return vertex_normals(unique, inv[faces])[inv]


def make_part(
    name: str,
    v: np.ndarray,
    f: np.ndarray,
    uv: np.ndarray,
    albedo,
    roughness: float,
    metallic: float = 0.0,
    texture: np.ndarray | None = None,
    meta: dict[str, Any] | None = None,
    role: str = "solid",
) -> Part:
    """A :class:`Part` with its vertex normals computed and degenerate triangles removed."""
    f = drop_degenerate(v, np.asarray(f, np.int64)).astype(np.int32)
    return Part(
        name,
        v,
        f,
        np.asarray(uv, float),
        welded_normals(v, f),
        cast(tuple[float, float, float], tuple(float(x) for x in albedo)),
        float(roughness),
        float(metallic),
        texture,
        dict(meta or {}),
        role,
    )


def grid_faces(n_rows: int, n_cols: int, wrap_cols: bool = False) -> np.ndarray:
    """Two triangles per quad of an (n_rows, n_cols) vertex grid, row-major; each triangle's
    normal is (d col) x (d row)."""
    idx = np.arange(n_rows * n_cols).reshape(n_rows, n_cols)
    if wrap_cols:
        a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
        c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    else:
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])


def _frames(center: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation-minimising frames (tangent, side, normal) along a polyline (N, 3)."""
    tang = np.gradient(center, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-30)
    side = np.zeros_like(center)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    s = np.cross(tang[0], ref)
    side[0] = s / np.linalg.norm(s)
    for i in range(1, len(center)):
        s = side[i - 1] - np.dot(side[i - 1], tang[i]) * tang[i]
        n = np.linalg.norm(s)
        side[i] = s / n if n > 1e-9 else side[i - 1]
    nrm = np.cross(side, tang)
    return tang, side, nrm


def tube(
    center: np.ndarray,
    radius: np.ndarray | float,
    n_ring: int = 16,
    caps: bool = True,
    ring_scale: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    loop: bool = False,
    uv_seam: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tube of ``radius`` (scalar or (N,)) around the polyline ``center`` (N, 3): vertices,
    faces (outward), uv (u along the tube, v around). ``caps`` closes the ends with a fan;
    ``loop`` joins the last ring to the first (a torus; no caps). ``ring_scale(t, phi)`` may
    modulate the radius per vertex ((N, R) → (N, R)). ``uv_seam``: each ring gets one more
    vertex, at the first one's position with v = 1, so the triangles closing the ring run from
    v = (R - 1) / R to 1 (without it they run back to v = 0 and squeeze the whole texture into
    one strip); for textures periodic in v (``tissue_texture(..., layout="tube")``)."""
    n = len(center)
    r = np.broadcast_to(np.asarray(radius, float), (n,))
    _, side, nrm = _frames(center)
    phi = np.linspace(0, 2 * math.pi, n_ring, endpoint=False)
    t = np.linspace(0.0, 1.0, n)
    rr = r[:, None] * (ring_scale(t[:, None], phi[None, :]) if ring_scale is not None else 1.0)
    ring = np.cos(phi)[None, :, None] * side[:, None, :] + np.sin(phi)[None, :, None] * nrm[:, None, :]
    v = center[:, None, :] + rr[..., None] * ring
    v_uv = phi / (2 * math.pi)
    if uv_seam:  # the first column again (exactly), at v = 1
        v = np.concatenate([v, v[:, :1]], axis=1)
        v_uv = np.append(v_uv, 1.0)
    cols = v.shape[1]
    v = v.reshape(-1, 3)
    idx = np.arange(n * cols).reshape(n, cols)
    # Ring i to ring i + 1 (and the last to the first for a loop): per ring pair, the triangles
    # (a, c, b) around the ring, then (b, c, d).
    a = idx if loop else idx[:-1]
    c = np.roll(idx, -1, axis=0)[: len(a)]
    if uv_seam:
        a, b, c, d = a[:, :-1], a[:, 1:], c[:, :-1], c[:, 1:]
    else:
        b, d = np.roll(a, -1, axis=1), np.roll(c, -1, axis=1)
    faces = [np.stack([np.stack([a, c, b], -1), np.stack([b, c, d], -1)], 1).reshape(-1, 3)]
    uv = np.stack([np.repeat(t, cols), np.tile(v_uv, n)], -1)
    if caps and not loop:
        c0, c1 = n * cols, n * cols + 1
        # Fans round the first and last rings (with uv_seam through the seam vertex, as the sides).
        first, last = idx[0], idx[-1]
        first_next, last_next = (first[1:], last[1:]) if uv_seam else (np.roll(first, -1), np.roll(last, -1))
        first, last = first[: len(first_next)], last[: len(last_next)]
        v = np.concatenate([v, center[[0, -1]]])
        faces.append(np.stack([np.full(n_ring, c0), first, first_next], -1))
        faces.append(np.stack([np.full(n_ring, c1), last_next, last], -1))
        uv = np.concatenate([uv, [[0.0, 0.5], [1.0, 0.5]]])
    f = np.concatenate(faces)
    return v, _orient_outward(v, f), uv


def _orient_outward(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Flip all faces if the mesh's signed volume is negative (a closed mesh faces outward)."""
    tri = v[f]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    return f[:, ::-1] if vol < 0 else f


def cylinder(radius: float, z0: float, z1: float, n: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed cylinder along +z from ``z0`` to ``z1``: vertices, faces, uv."""
    center = np.array([[0.0, 0.0, z0], [0.0, 0.0, z1]])
    return tube(center, radius, n)


def box(
    ext: tuple[float, float, float], center: tuple[float, float, float] = (0.0, 0.0, 0.0), n: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed box with ``n`` x ``n`` quads per face and separate UVs per face (top face +z maps
    to the whole [0, 1]² texture; the sides use thin strips at its border)."""
    g = np.linspace(-0.5, 0.5, n + 1)
    a, b = np.meshgrid(g, g, indexing="ij")
    verts, faces, uvs = [], [], []
    off = 0
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((n + 1, n + 1, 3))
            u_ax, v_ax = [k for k in range(3) if k != axis]
            p[..., axis] = sign * 0.5
            p[..., u_ax], p[..., v_ax] = a, b
            f = grid_faces(n + 1, n + 1)
            # Outward: the normal (d col) x (d row) must point along sign * axis.
            if np.cross(np.eye(3)[v_ax], np.eye(3)[u_ax])[axis] * sign < 0:
                f = f[:, ::-1]
            uv = np.stack([a + 0.5, b + 0.5], -1).reshape(-1, 2)
            if axis != 2 or sign < 0:
                uv = uv * 0.02  # sides and bottom: plain colour from the texture's corner
            verts.append(p.reshape(-1, 3) * np.asarray(ext) + np.asarray(center))
            faces.append(f + off)
            uvs.append(uv)
            off += (n + 1) ** 2
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(uvs)


def beam(
    length: float,
    width: tuple[float, float],
    thickness: tuple[float, float],
    curve: float = 0.0,
    n: int = 8,
    y_offset: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed tapered beam (a jaw or blade) from the pivot at z = 0 to its tip at z = -length:
    rectangular section ``width`` (x) x ``thickness`` (y), each (at pivot, at tip), bent by
    ``curve`` metres in +x at the tip (quadratic), its section centred at y = ``y_offset``."""
    s = np.linspace(0.0, 1.0, n + 1)
    w = width[0] + (width[1] - width[0]) * s
    h = thickness[0] + (thickness[1] - thickness[0]) * s
    cx = curve * s**2
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) / 2
    ring = np.stack(
        [
            cx[:, None] + corners[None, :, 0] * w[:, None],
            y_offset + corners[None, :, 1] * h[:, None],
            np.repeat(-length * s[:, None], 4, axis=1),
        ],
        -1,
    )
    v = ring.reshape(-1, 3)
    f = grid_faces(n + 1, 4, wrap_cols=True)
    last = 4 * n
    f = np.concatenate([f, [[0, 2, 1], [0, 3, 2], [last, last + 1, last + 2], [last, last + 2, last + 3]]])
    uv = np.stack([np.repeat(s, 4), np.tile(np.arange(4) / 4, n + 1)], -1)
    return v, _orient_outward(v, f), uv


def rotate(v: np.ndarray, axis: int, angle: float, pivot: np.ndarray) -> np.ndarray:
    """Rotate points (N, 3) by ``angle`` rad about the coordinate axis ``axis`` through ``pivot``."""
    c, s = math.cos(angle), math.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    out = v - pivot
    a, b = out[:, i].copy(), out[:, j].copy()
    if axis == 1:  # right-handed about y: z -> x
        out[:, i], out[:, j] = c * a + s * b, -s * a + c * b
    else:
        out[:, i], out[:, j] = c * a - s * b, s * a + c * b
    return out + pivot


def closed_and_manifold(vertices: np.ndarray, faces: np.ndarray, decimals: int = 9) -> bool:
    """Whether the mesh, with coincident vertices welded, is a closed 2-manifold (every edge
    belongs to exactly two faces)."""
    _, inv = np.unique(np.round(vertices, decimals), axis=0, return_inverse=True)
    f = inv.ravel()[faces]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    e = e[e[:, 0] != e[:, 1]]
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(len(counts)) and bool(np.all(counts == 2))


def outward_closed(vertices: np.ndarray, faces: np.ndarray, decimals: int = 9) -> bool:
    """Whether the mesh, with coincident vertices welded, is closed and consistently wound with
    its normals outward: every directed edge once and its reverse once, no degenerate edge, and a
    positive signed volume. A camera outside such a mesh sees only its front faces, so a renderer
    may cull the back ones without changing a pixel."""
    if len(faces) == 0:
        return False
    welded = weld(vertices, decimals)
    f = (faces if welded is None else welded[1][faces]).astype(np.int64)
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    if np.any(a == b):
        return False
    n = int(f.max()) + 1
    key = np.sort(a * n + b)
    if np.any(key[1:] == key[:-1]) or not np.array_equal(key, np.sort(b * n + a)):
        return False
    t = vertices[faces]
    volume = float(np.einsum("ij,ij->", t[:, 0], np.cross(t[:, 1], t[:, 2]))) / 6.0
    return volume > 0


@dataclass(frozen=True)
class GenOptions:
    """What a recipe sets for a generator beyond scale and material: ``deformation`` (multiplies
    the shape noise), texture pattern strengths (None: the organ type's profile), the texture
    size in texels (0: the profile's), and for instruments the jaw opening and wrist angles."""

    deformation: float = 1.0
    mottling: float | None = None
    vessels: float | None = None
    fat: float | None = None
    blood: float = 0.0
    texture_size: int = 0
    jaw_deg: float | None = None
    wrist_pitch_deg: float = 0.0
    wrist_yaw_deg: float = 0.0


def triangulate(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons: (T, 3) corner positions into ``indices`` and the face of each."""
    if np.all(counts == 3):
        n = len(counts)
        return np.arange(3 * n).reshape(n, 3), np.arange(n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tris, face = [], []
    for f, (s, c) in enumerate(zip(starts, counts, strict=True)):
        for k in range(1, c - 1):
            tris.append((s, s + k, s + k + 1))
            face.append(f)
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3), np.asarray(face, dtype=np.int64)
