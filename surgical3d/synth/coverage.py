"""Cheap view checks without rendering: a low-resolution numpy z-buffer of the scene's
triangles (what a camera sees, and how much of it is tissue), and whether a point lies inside
tissue (solid organs by their bounding boxes, sheets by their height field)."""

from __future__ import annotations

import math

import numpy as np

from .. import stereo_rig
from .records import Instance

GRID_WIDTH = 64  # columns of the coverage z-buffer


def world_vertices(inst: Instance) -> np.ndarray:
    """All of an instance's vertices (N, 3) in the world frame."""
    v = np.concatenate([p.vertices for p in inst.parts])
    return stereo_rig.transform(inst.object2world, v)


def world_triangles(instances: list[Instance]) -> np.ndarray:
    """(T, 3, 3) world-frame triangles of ``instances``."""
    out = [stereo_rig.transform(inst.object2world, p.vertices)[p.faces] for inst in instances for p in inst.parts]
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def grid_K(K: np.ndarray, W: int, H: int, grid_w: int = GRID_WIDTH) -> tuple[np.ndarray, int, int]:
    """Intrinsics and size of the coverage grid for a W x H camera (same field of view)."""
    s = grid_w / W
    gh = max(4, round(H * s))
    Kg = K.copy()
    Kg[0, :] *= s
    Kg[1, :] *= gh / H
    Kg[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    Kg[1, 2] = (K[1, 2] + 0.5) * gh / H - 0.5
    return Kg, grid_w, gh


def zbuffer(tri_world: np.ndarray, cam2world: np.ndarray, K: np.ndarray, W: int, H: int) -> np.ndarray:
    """z-depth (H, W) of the nearest triangle at each pixel centre (0: none), for triangles
    (T, 3, 3) in world coordinates. Triangles reaching behind the camera are skipped."""
    depth = np.zeros((H, W))
    if len(tri_world) == 0:
        return depth
    w2c = np.linalg.inv(cam2world)
    # One (3T, 3) product: numpy runs a stacked (T, 3, 3) one as T small ones.
    pc = (tri_world.reshape(-1, 3) @ w2c[:3, :3].T).reshape(tri_world.shape) + w2c[:3, 3]
    z = pc[..., 2]
    pc = pc[(z[:, 0] > 1e-4) & (z[:, 1] > 1e-4) & (z[:, 2] > 1e-4)]
    if len(pc) == 0:
        return depth
    z = pc[..., 2]
    u = K[0, 0] * pc[..., 0] / z + K[0, 2]
    v = K[1, 1] * pc[..., 1] / z + K[1, 2]
    # Extremes over the three corners (pairwise: numpy's reductions over an axis of 3 are slow).
    u_lo, u_hi = np.minimum(np.minimum(u[:, 0], u[:, 1]), u[:, 2]), np.maximum(np.maximum(u[:, 0], u[:, 1]), u[:, 2])
    v_lo, v_hi = np.minimum(np.minimum(v[:, 0], v[:, 1]), v[:, 2]), np.maximum(np.maximum(v[:, 0], v[:, 1]), v[:, 2])
    u0 = np.ceil(u_lo).clip(0, W - 1).astype(np.int64)
    u1 = np.floor(u_hi).clip(-1, W - 1).astype(np.int64)
    v0 = np.ceil(v_lo).clip(0, H - 1).astype(np.int64)
    v1 = np.floor(v_hi).clip(-1, H - 1).astype(np.int64)
    ok = (u1 >= u0) & (v1 >= v0) & (u_hi >= 0) & (v_hi >= 0) & (u_lo <= W - 1) & (v_lo <= H - 1)
    u, v, z, u0, v0 = u[ok], v[ok], z[ok], u0[ok], v0[ok]
    nu, nv = (u1[ok] - u0 + 1), (v1[ok] - v0 + 1)
    n = nu * nv
    if n.sum() == 0:
        return depth
    tri = np.repeat(np.arange(len(n)), n)
    local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    pu = u0[tri] + local % nu[tri]
    pv = v0[tri] + local // nu[tri]
    # Barycentric coordinates of the pixel centre in the projected triangle.
    ax, ay = u[tri, 0], v[tri, 0]
    bx, by = u[tri, 1] - ax, v[tri, 1] - ay
    cx, cy = u[tri, 2] - ax, v[tri, 2] - ay
    px, py = pu - ax, pv - ay
    den = bx * cy - by * cx
    good = np.abs(den) > 1e-12
    den = np.where(good, den, 1.0)
    l1 = (px * cy - py * cx) / den
    l2 = (bx * py - by * px) / den
    l0 = 1 - l1 - l2
    inside = good & (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
    zt = z[tri]
    inv_z = l0 / zt[:, 0] + l1 / zt[:, 1] + l2 / zt[:, 2]  # 1/z is linear in screen space
    pix = (pv * W + pu)[inside]
    zi = 1.0 / inv_z[inside]
    best = np.full(H * W, np.inf)
    np.minimum.at(best, pix, zi)
    best[~np.isfinite(best)] = 0.0
    return best.reshape(H, W)


def view_fractions(tissue_depth: np.ndarray, tool_depth: np.ndarray) -> tuple[float, float]:
    """(visible tissue, visible instrument) shares of the image from the two z-buffers."""
    tool = (tool_depth > 0) & ((tissue_depth == 0) | (tool_depth < tissue_depth))
    tissue = (tissue_depth > 0) & ~tool
    return float(tissue.mean()), float(tool.mean())


class FloorSurface:
    """The height of a floor sheet generated on a regular grid (``gen_tissue_bed``: an n x n grid
    of vertices, rows along y, triangulated by ``grid_faces``) at any (x, y) inside it, exactly
    on its triangles. :meth:`of` returns None for floors that are not such a grid (user meshes),
    which then get no settling."""

    def __init__(self, x: np.ndarray, y: np.ndarray, z: np.ndarray):
        self.x, self.y, self.z = x, y, z  # column positions (n,), row positions (n,), heights (n, n)

    @classmethod
    def of(cls, floor: Instance) -> FloorSurface | None:
        if len(floor.parts) != 1 or not np.allclose(floor.object2world, np.eye(4)):
            return None
        v = world_vertices(floor)
        n = math.isqrt(len(v))
        if n < 2 or n * n != len(v):
            return None
        g = v.reshape(n, n, 3)
        x, y = g[0, :, 0], g[:, 0, 1]
        regular = np.array_equal(g[..., 0], np.broadcast_to(x, (n, n))) and np.array_equal(
            g[..., 1], np.broadcast_to(y[:, None], (n, n))
        )
        if not regular or not (np.all(np.diff(x) > 0) and np.all(np.diff(y) > 0)):
            return None
        return cls(x, y, g[..., 2])

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Heights (N,) at ``xy`` (N, 2), clamped to the sheet's edge outside it. Each grid cell is
        two triangles split along the diagonal from its (row, col + 1) to its (row + 1, col)
        corner, as ``grid_faces`` makes them."""
        x, y, z = self.x, self.y, self.z
        j = np.clip(np.searchsorted(x, xy[:, 0]) - 1, 0, len(x) - 2)
        i = np.clip(np.searchsorted(y, xy[:, 1]) - 1, 0, len(y) - 2)
        s = np.clip((xy[:, 0] - x[j]) / (x[j + 1] - x[j]), 0.0, 1.0)
        t = np.clip((xy[:, 1] - y[i]) / (y[i + 1] - y[i]), 0.0, 1.0)
        za, zb, zc, zd = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
        lower = za + s * (zb - za) + t * (zc - za)  # triangle (a, b, c): s + t <= 1
        upper = zd + (1 - s) * (zc - zd) + (1 - t) * (zb - zd)  # triangle (b, d, c)
        return np.where(s + t <= 1.0, lower, upper)


class TissueIndex:
    """What :func:`inside_tissue` reads of each tissue instance, taken once for instances that
    stay put while many points are checked (a sample's camera poses): the world vertices of
    floors and ceilings, the bounding box of solid organs."""

    def __init__(self, instances: list[Instance]):
        # In the instances' order: (class, role, world vertices of a sheet or None, box min, box max).
        self.entries: list[tuple[str, str, np.ndarray | None, np.ndarray, np.ndarray]] = []
        for inst in instances:
            if not inst.is_tissue:
                continue
            v = world_vertices(inst)
            role = inst.parts[0].role
            sheet = v if role in ("floor", "ceiling") else None
            self.entries.append((inst.class_name, role, sheet, v.min(0), v.max(0)))

    def inside(self, point: np.ndarray, margin: float, ceilings: bool = True) -> str | None:
        """:func:`inside_tissue` of ``point`` against the indexed instances."""
        for name, role, sheet, lo, hi in self.entries:
            if sheet is None:
                if np.all(point > lo - margin) and np.all(point < hi + margin):
                    return f"inside_{name}"
                continue
            if not ceilings and role == "ceiling":
                continue
            near = np.sum((sheet[:, :2] - point[:2]) ** 2, axis=1) < 0.01**2
            if not near.any():
                continue
            if role == "floor" and point[2] < sheet[near, 2].max() + margin:
                return f"below_{name}"
            if role == "ceiling" and point[2] > sheet[near, 2].min() - margin:
                return f"above_{name}"
        return None


def inside_tissue(point: np.ndarray, instances: list[Instance], margin: float, ceilings: bool = True) -> str | None:
    """Why ``point`` cannot hold the lens (inside or too near tissue), or None. Solid organs
    use their bounding box grown by ``margin``; floors must lie below the point and ceilings
    above it (by ``margin``) at its (x, y); ``ceilings=False`` skips the latter (the scope
    shaft passes through the abdominal wall at its trocar). For many points against the same
    instances, build a :class:`TissueIndex` once."""
    return TissueIndex(instances).inside(point, margin, ceilings)
