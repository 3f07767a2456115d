"""The composer's cheap view checks: the lens-in-tissue test, organ footprints and the z-buffer,
against geometry worked out by hand."""

from __future__ import annotations

import math
from pathlib import Path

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


def test_floor_surface_is_the_height_of_the_floors_own_triangles():
    from surgical3d.assets.organs import gen_tissue_bed

    part = gen_tissue_bed(np.random.default_rng(3), 1.0, (0.5, 0.2, 0.2), 0.5, n=9)[0]
    floor = records.Instance("bed", "/World/Anatomy/bed", 1, [part], np.eye(4))
    surface = coverage.FloorSurface.of(floor)
    assert surface is not None
    xy = np.random.default_rng(0).uniform(-0.29, 0.29, (200, 2))
    # By brute force: the triangle whose (x, y) holds the point, its plane's height there.
    tri = part.vertices[part.faces]
    expected = np.full(len(xy), np.nan)
    for k, (x, y) in enumerate(xy):
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        den = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
        l1 = ((x - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (y - a[:, 1])) / den
        l2 = ((b[:, 0] - a[:, 0]) * (y - a[:, 1]) - (x - a[:, 0]) * (b[:, 1] - a[:, 1])) / den
        inside = np.flatnonzero((l1 >= -1e-12) & (l2 >= -1e-12) & (l1 + l2 <= 1 + 1e-12))
        t = inside[0]
        expected[k] = a[t, 2] + l1[t] * (b[t, 2] - a[t, 2]) + l2[t] * (c[t, 2] - a[t, 2])
    np.testing.assert_allclose(surface.height(xy), expected, atol=1e-12)
    # A sheet that is no regular grid, or moved: no surface (its organs are not settled).
    moved = records.Instance("bed", "/World/Anatomy/bed", 1, [part], _yaw(0.3, np.zeros(3)))
    assert coverage.FloorSurface.of(moved) is None


def test_organs_rest_on_the_bed_without_sinking_into_it():
    from surgical3d.recipe import load_recipe
    from surgical3d.synth import draw_sample
    from surgical3d.synth.sampling import SETTLE_SOFTNESS_M

    recipe = load_recipe(Path(__file__).resolve().parents[2] / "recipes" / "surgical3d.toml")
    lowest = []
    for index in range(4):
        sample = draw_sample(recipe, index)
        floor = next(i for i in sample.instances if i.parts[0].role == "floor")
        surface = coverage.FloorSurface.of(floor)
        assert surface is not None
        for inst in sample.instances:
            if inst.is_tissue and inst.parts[0].role == "solid":
                w = coverage.world_vertices(inst)
                lowest.append(float((w[:, 2] - surface.height(w[:, :2])).min()))
    # Every organ above the bed (they were placed 3 mm into it), its lowest point within a
    # softness of it: resting on it, not floating.
    assert len(lowest) >= 8
    assert min(lowest) > 0 and max(lowest) < SETTLE_SOFTNESS_M, lowest
