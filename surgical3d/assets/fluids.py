"""Fluids on tissue: blood and irrigation fluid pooled in a surface's upward-facing concavities.

A pool is a per-vertex film weight in [0, 1] (0 dry, 1 under the pool) that the renderer shades
as a smooth, clear-coated layer over the tissue: the micro-relief does not show through it, so
its highlight is one sharp reflection instead of sparkles, and a bloody pool tints what lies
under it (``surgical3d.synth.raster``, ``film``). Geometry is unchanged: depth and ids never see
a film. Where the pools form: the surface's concavity (:func:`concavity`, smoothed over a few
millimetres) ranked together with a smooth random field (so pools are not all the same shape),
on vertices whose world normal faces up (fluid runs off walls and ceilings).
"""

from __future__ import annotations

import numpy as np

from .geometry import mesh_edges, smooth_field, weld

#: Linear colour of a blood film's body (close to the textures' blood stains, ``BLOOD_RGB``) and
#: how much of the tissue colour it hides at full weight; irrigation (saline) is clear.
BLOOD_FILM_RGB = (0.12, 0.008, 0.01)
BLOOD_FILM_OPACITY = 0.9
#: Pools do not form on convexity tighter than this radius (m): a vessel's or a bowel loop's
#: crown sheds fluid; smoothing of the concavity (``SMOOTH_ITERS``) spans a few edges (~5 mm).
MIN_RADIUS_M = 0.03
SMOOTH_ITERS = 4


def _graph(vertices: np.ndarray, faces: np.ndarray):
    """The welded mesh: unique vertices (U, 3), each vertex's index into them (N,), and the
    welded edges (E, 2) — so a UV seam does not cut a vertex's ring of neighbours in two."""
    welded = weld(vertices)
    unique, inv = welded if welded is not None else (vertices, np.arange(len(vertices)))
    return unique, inv, mesh_edges(inv[faces])


def _neighbour_mean(values: np.ndarray, edges: np.ndarray, n: int) -> np.ndarray:
    """Mean of ``values`` (n,) or (n, k) over each vertex's neighbours (isolated: itself)."""
    deg = np.bincount(edges.ravel(), minlength=n).astype(float)
    v = values.reshape(n, -1)
    s = np.stack(
        [
            np.bincount(edges[:, 0], v[edges[:, 1], c], n) + np.bincount(edges[:, 1], v[edges[:, 0], c], n)
            for c in range(v.shape[1])
        ],
        axis=1,
    )
    out = np.where(deg[:, None] > 0, s / np.maximum(deg, 1)[:, None], v)
    return out.reshape(values.shape)


def concavity(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Per-vertex concavity in 1/m from the umbrella Laplacian: twice the offset of the
    neighbours' mean from the vertex along its unit normal, over the mean squared edge length.
    With outward normals it is minus the mean curvature (k1 + k2) / 2: -1/R on a sphere of
    radius R, 0 on a plane, positive in a dent or fold; coincident seam vertices share one value."""
    unique, inv, edges = _graph(vertices, faces)
    return _welded_concavity(unique, inv, edges, normals)[inv]


def _welded_concavity(unique: np.ndarray, inv: np.ndarray, edges: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """:func:`concavity` per welded vertex (U,)."""
    n = len(unique)
    nrm = np.stack([np.bincount(inv, normals[:, c], n) for c in range(3)], axis=1).astype(float)
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    lap = _neighbour_mean(unique, edges, n) - unique
    e2 = np.sum((unique[edges[:, 0]] - unique[edges[:, 1]]) ** 2, axis=1)
    deg = np.bincount(edges.ravel(), minlength=n)
    mean_e2 = (np.bincount(edges[:, 0], e2, n) + np.bincount(edges[:, 1], e2, n)) / np.maximum(deg, 1)
    return 2.0 * np.sum(lap * nrm, axis=1) / np.maximum(mean_e2, 1e-30)


def pooled_film(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    amount: float,
    rng: np.random.Generator,
    up: np.ndarray | None = None,
) -> np.ndarray:
    """Film weights (N,) float32 in [0, 1]: pools over about ``amount`` (a fraction) of the
    vertices (fewer where fewer face up), in the most concave, level places (``up``: each vertex
    normal's world z; None: object +z is up), with soft edges. Always draws the same from
    ``rng``."""
    field = smooth_field(rng, 6, (1.5, 4.0))
    unique, inv, edges = _graph(vertices, faces)
    n = len(unique)
    k = _welded_concavity(unique, inv, edges, normals)
    for _ in range(SMOOTH_ITERS):
        k = 0.5 * k + 0.5 * _neighbour_mean(k, edges, n)
    k = k[inv]
    lo, hi = vertices.min(0), vertices.max(0)
    p = (vertices - (lo + hi) / 2) / max(float(np.max(hi - lo)) / 2, 1e-9)
    nz = (normals[:, 2] if up is None else np.asarray(up)).astype(float)
    # Fluid rests on level ground: none where the normal is tilted past ~78° from up (walls,
    # ceilings) or the surface is more convex than MIN_RADIUS_M; level places are preferred.
    valid = (nz > 0.2) & (k * MIN_RADIUS_M >= -1.0)
    score = np.clip(k * MIN_RADIUS_M, -1.0, 3.0) + 0.6 * field(p) - 2.0 * (1.0 - np.clip((nz - 0.2) / 0.4, 0.0, 1.0))
    film = np.zeros(len(vertices), np.float32)
    if amount <= 0 or not valid.any():
        return film
    ranked = np.sort(score[valid])[::-1]
    t = ranked[min(int(amount * len(vertices)), len(ranked) - 1)]
    x = np.clip((score[valid] - t) / 0.15 + 0.5, 0.0, 1.0)
    film[valid] = x * x * (3 - 2 * x)
    return film


def film_color(blood: float) -> tuple[float, float, float, float]:
    """The film's linear body colour and opacity (RGBA) for a fluid that is ``blood`` parts
    blood (0: clear irrigation, 1: blood): blood's colour at ``blood`` times blood's opacity.
    Saline dilutes the blood, it does not whiten it: the shader mixes the tissue colour toward
    blood's by the opacity, so a diluted film darkens and reddens the tissue under it and never
    lightens it (a mix toward white over dark liver read as pale patches)."""
    b = float(np.clip(blood, 0.0, 1.0))
    return (*(float(c) for c in BLOOD_FILM_RGB), b * BLOOD_FILM_OPACITY)  # type: ignore[return-value]


__all__ = ["BLOOD_FILM_OPACITY", "BLOOD_FILM_RGB", "concavity", "film_color", "pooled_film"]
