"""Test helpers: the checkout's paths, the CLI as a user runs it, stages built from analytic
geometry, and an independent float64 ray caster."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from surgical3d import stereo_rig
from surgical3d.assets import Part, uv_sphere, vertex_normals
from surgical3d.synth import Instance, Sample, template_path

ROOT = Path(__file__).resolve().parents[1]
QUICKSTART = ROOT / "surgical3d" / "recipes" / "quickstart.toml"


def cli(*args: str, cwd: Path = ROOT, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``surgical3d ARGS`` in a fresh process, as a user would."""
    return subprocess.run(
        [sys.executable, "-m", "surgical3d.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout
    )


def shard_bytes(root: Path) -> dict[str, bytes]:
    """File name → bytes of every shard of a dataset directory."""
    return {p.name: p.read_bytes() for p in sorted((root / "data").glob("*.parquet"))}


def plane_part(center, normal, size=1.0, n=2, albedo=(0.5, 0.5, 0.5)) -> Part:
    """A square (n x n quads) of side ``size`` centred at ``center`` facing ``normal``."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    g = np.linspace(-size / 2, size / 2, n + 1)
    x, y = np.meshgrid(g, g)
    v = np.asarray(center, float) + x.reshape(-1, 1) * a + y.reshape(-1, 1) * b
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    f = np.concatenate(
        [
            np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1]], -1).reshape(-1, 3),
            np.stack([idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 3),
        ]
    )
    # Face the normal.
    tri = v[f]
    if np.dot(np.cross(tri[0, 1] - tri[0, 0], tri[0, 2] - tri[0, 0]), normal) < 0:
        f = f[:, ::-1]
    uv = np.c_[x.ravel() / size + 0.5, y.ravel() / size + 0.5]
    return Part("plane", v, f.astype(np.int32), uv, np.tile(normal, (len(v), 1)), albedo, 0.5)


def sphere_part(center, radius, res=(48, 96), albedo=(0.5, 0.5, 0.5)) -> Part:
    v, f, uv = uv_sphere(*res)
    v = v * radius + np.asarray(center, float)
    return Part("sphere", v, f, uv, vertex_normals(v, f), albedo, 0.5)


def make_sample(
    parts_by_instance,
    K,
    cam2world,
    baseline=0.005,
    W=64,
    H=48,
    T_left_right=None,
    K_right=None,
    znear=0.01,
    zfar=0.65535,
) -> Sample:
    """A Sample holding given parts (world frame) with instance ids 1, 2, ..."""
    inst = [
        Instance(f"obj{i}", f"/World/Anatomy/obj{i}", i + 1, parts, np.eye(4))
        for i, parts in enumerate(parts_by_instance)
    ]
    T_lr = stereo_rig.right_in_left(baseline) if T_left_right is None else T_left_right
    light = {
        "candela": 0.01,
        "exposure_ev": 0.0,
        "cone_angle_deg": 60.0,
        "softness": 0.5,
        "offset_m": 0.002,
        "color_temperature_k": 6500.0,
        "ambient": 0.2,
    }
    return Sample(
        0,
        "test-00000000",
        "test-00000000",
        W,
        H,
        np.asarray(K, float),
        np.asarray(K if K_right is None else K_right, float),
        np.asarray(cam2world, float),
        T_lr,
        baseline,
        light,
        {"vignetting": 0.0, "noise_std": 0.0, "noise_seed": 0},
        znear,
        zfar,
        template_path("empty"),
        inst,
        {},
    )


def raycast_depth(
    vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, cam2world: np.ndarray, W: int, H: int
) -> np.ndarray:
    """Exact z-depth (H, W) float64 of a triangle mesh (world frame) by Moller-Trumbore ray casting
    through pixel centres (u, v) with rays K^-1 [u, v, 1]; 0 where nothing is hit."""
    w2c = np.linalg.inv(cam2world)
    v_cam = vertices @ w2c[:3, :3].T + w2c[:3, 3]
    u, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    best = np.full(len(rays), np.inf)
    tri = v_cam[faces]
    p0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    # With every vertex in front of the camera, a ray can hit only inside the bounding box of the
    # projected vertices (each triangle projects inside it): cast only those (small meshes).
    todo = np.arange(len(rays))
    if (v_cam[:, 2] > 0).all():
        uv = v_cam[:, :2] / v_cam[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        lo, hi = np.floor(uv.min(0)) - 1, np.ceil(uv.max(0)) + 1
        pu, pv = u.ravel(), vv.ravel()
        todo = np.nonzero((pu >= lo[0]) & (pu <= hi[0]) & (pv >= lo[1]) & (pv <= hi[1]))[0]
    for s in range(0, len(todo), 256):
        idx = todo[s : s + 256]
        d = rays[idx, None, :]
        pvec = np.cross(d, e2[None])
        det = np.sum(e1[None] * pvec, -1)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1), 0)
        tvec = -p0[None]
        a = np.sum(tvec * pvec, -1) * inv
        qvec = np.cross(tvec, e1[None])
        b = np.sum(d * qvec, -1) * inv
        t = np.sum(e2[None] * qvec, -1) * inv
        hit = ok & (a >= 0) & (b >= 0) & (a + b <= 1) & (t > 0)
        t = np.where(hit, t, np.inf)
        best[idx] = t.min(1)
    best[~np.isfinite(best)] = 0  # ray z component is 1, so t is z-depth
    return best.reshape(H, W)
