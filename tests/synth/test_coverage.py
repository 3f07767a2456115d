"""The composer's cheap view checks: the lens-in-tissue test, organ footprints and the z-buffer,
against geometry worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surgical3d import stereo_rig
from surgical3d.assets.geometry import cube_sphere, grid_faces, make_part
from surgical3d.synth import coverage, records
from surgical3d.synth.sampling import _footprint, _hull_vertices, _yaw


def _box(name: str, lo, hi) -> records.Instance:
    v, f, uv = cube_sphere(4)
    v = v / np.abs(v).max(1, keepdims=True)  # the cube-sphere back on its cube, [-1, 1]^3
    v = np.asarray(lo) + (v + 1) / 2 * (np.asarray(hi) - np.asarray(lo))
    return records.Instance(
        name, f"/World/Anatomy/{name}", 1, [make_part(name, v, f, uv, (0.5, 0.2, 0.2), 0.5)], np.eye(4)
    )


def _sheet(name: str, role: str, z: float, n: int = 41, half: float = 0.1) -> records.Instance:
    g = np.linspace(-half, half, n)
    x, y = np.meshgrid(g, g)
    v = np.stack([x.ravel(), y.ravel(), np.full(n * n, z)], axis=1)
    uv = np.zeros((n * n, 2))
    part = make_part(name, v, grid_faces(n, n), uv, (0.5, 0.2, 0.2), 0.5, role=role)
    return records.Instance(name, f"/World/Anatomy/{name}", 2, [part], np.eye(4))


def test_lens_checks_boxes_floors_and_ceilings():
    liver = _box("liver", (-0.02, -0.02, 0.0), (0.02, 0.02, 0.03))
    bed = _sheet("bed", "floor", 0.0)
    wall = _sheet("wall", "ceiling", 0.2)
    tool = _box("grasper", (0.05, 0.05, 0.05), (0.06, 0.06, 0.06))
    tool.is_tissue = False
    scene = [bed, liver, wall, tool]
    index = coverage.TissueIndex(scene)
    cases = [
        ((0.0, 0.0, 0.01), 0.0, True, "inside_liver"),
        ((0.0, 0.0, 0.035), 0.0, True, None),  # 5 mm above the box
        ((0.0, 0.0, 0.035), 0.01, True, "inside_liver"),  # ... within a 10 mm margin
        ((0.05, 0.0, 0.004), 0.005, True, "below_bed"),  # 4 mm above the floor, 5 mm asked
        ((0.05, 0.0, 0.006), 0.005, True, None),
        ((0.05, 0.0, 0.196), 0.005, True, "above_wall"),
        ((0.05, 0.0, 0.196), 0.005, False, None),  # the scope shaft crosses the wall
        ((0.055, 0.055, 0.055), 0.0, True, None),  # inside the instrument: not tissue
        ((0.5, 0.5, 0.1), 0.005, True, None),  # beyond the sheets' extent (no vertex within 1 cm)
    ]
    for point, margin, ceilings, why in cases:
        p = np.array(point)
        assert index.inside(p, margin, ceilings) == why, (point, margin, ceilings)
        assert coverage.inside_tissue(p, scene, margin, ceilings) == why


def test_footprint_from_the_hull_equals_the_footprint_of_every_vertex():
    organ = _box("stomach", (-0.03, -0.01, 0.0), (0.05, 0.02, 0.04))
    hull = _hull_vertices(organ)
    assert len(hull) < len(organ.parts[0].vertices) / 4
    for theta in np.linspace(0.0, 2 * math.pi, 7):
        organ.object2world = _yaw(theta, np.array([0.01, -0.02, 0.003]))
        c_all, r_all = _footprint(organ)
        c_hull, r_hull = _footprint(organ, hull)
        np.testing.assert_allclose(c_hull, c_all, atol=1e-12)
        assert r_hull == pytest.approx(r_all, abs=1e-12)
        # By hand: the box's (x, y) corners turned by theta about z, then shifted.
        corners = np.array([[x, y, 0.0] for x in (-0.03, 0.05) for y in (-0.01, 0.02)])
        w = stereo_rig.transform(organ.object2world, corners)[:, :2]
        centre = (w.min(0) + w.max(0)) / 2
        np.testing.assert_allclose(c_all, centre, atol=1e-12)
        assert r_all == pytest.approx(np.linalg.norm(w - centre, axis=1).max(), abs=1e-12)


def test_zbuffer_of_a_fronto_parallel_square():
    # A 4 x 4 cm square 10 cm in front of the camera, seen by a 64 x 48 pinhole (f = 40 px):
    # it covers |u - cx| <= 40 * 0.02 / 0.1 = 8 px around the centre, at z = 0.1 everywhere.
    K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
    v = np.array([[-0.02, -0.02, 0.1], [0.02, -0.02, 0.1], [0.02, 0.02, 0.1], [-0.02, 0.02, 0.1]])
    tris = v[np.array([[0, 1, 2], [0, 2, 3]])]
    depth = coverage.zbuffer(tris, np.eye(4), K, 64, 48)
    u, w = np.meshgrid(np.arange(64), np.arange(48))
    inside = (np.abs(u - 31.5) <= 8) & (np.abs(w - 23.5) <= 8)
    np.testing.assert_allclose(depth[inside], 0.1, rtol=1e-12)
    assert (depth[~inside] == 0).all()
    # Behind the camera: skipped.
    assert (coverage.zbuffer(tris * np.array([1, 1, -1]), np.eye(4), K, 64, 48) == 0).all()
