"""Procedural assets: closed, clean, deterministic meshes of realistic size; textures; user meshes."""

from __future__ import annotations

import numpy as np
import pytest

from surgical3d.assets import (
    DEFAULT_ALBEDO,
    GENERATORS,
    TOOLS,
    GenOptions,
    closed_and_manifold,
    face_areas,
    load_mesh,
)
from surgical3d.assets.textures import TextureParams, linear_to_srgb8, tissue_texture
from surgical3d.errors import AssetError


def _gen(kind, seed=0, **opts):
    alb = tuple(float(np.mean(r)) for r in DEFAULT_ALBEDO[kind])
    return GENERATORS[kind](np.random.default_rng(seed), 1.0, alb, 0.5, GenOptions(**opts))


@pytest.mark.parametrize("kind", sorted(GENERATORS))
def test_every_generator_makes_clean_deterministic_meshes(kind):
    parts = _gen(kind)
    again = _gen(kind)
    assert parts and len(parts) == len(again)
    for p, q in zip(parts, again):
        np.testing.assert_array_equal(p.vertices, q.vertices)
        assert p.faces.dtype == np.int32 and p.faces.min() >= 0 and p.faces.max() < len(p.vertices)
        assert face_areas(p.vertices, p.faces).min() > 1e-14, f"{kind}/{p.name} has degenerate faces"
        assert np.isfinite(p.normals).all() and np.allclose(np.linalg.norm(p.normals, axis=1), 1, atol=1e-6)
        assert p.uv.shape == (len(p.vertices), 2) and p.uv.min() >= 0 and p.uv.max() <= 1
        if p.role == "solid":
            assert closed_and_manifold(p.vertices, p.faces), f"{kind}/{p.name} is not closed"
        if p.texture is not None:
            assert p.texture.dtype == np.uint8 and p.texture.ndim == 3
    assert not np.array_equal(_gen(kind, 1)[0].vertices, parts[0].vertices) or kind in ("sphere", "suture_pad", *TOOLS)


def _extent_cm(parts):
    v = np.concatenate([p.vertices for p in parts])
    return np.sort(np.ptp(v, axis=0))[::-1] * 100


@pytest.mark.parametrize(
    ("kind", "longest_cm"),
    [
        ("liver", (12, 17.5)),
        ("gallbladder", (7, 10)),
        ("kidney", (9, 13)),
        ("spleen", (10, 14)),
        ("stomach", (11, 20)),
        ("colon", (17, 30)),
    ],
)
def test_organ_sizes_follow_the_domain_facts(kind, longest_cm):
    for seed in range(5):
        ext = _extent_cm(_gen(kind, seed))
        assert longest_cm[0] <= ext[0] <= longest_cm[1], (kind, seed, ext)


def test_tube_organs_have_their_diameters():
    for seed in range(5):
        assert 2.4 <= 2 * _gen("small_bowel", seed)[0].meta["radius_m"] * 100 <= 3.0
        assert 5.0 <= 2 * _gen("colon", seed)[0].meta["radius_m"] * 100 <= 7.0


@pytest.mark.parametrize("tool", sorted(TOOLS))
def test_instruments_have_real_dimensions_and_articulated_jaws(tool):
    closed = _gen(tool, jaw_deg=0.0)
    opened = _gen(tool, jaw_deg=40.0)
    shaft = closed[0]
    assert abs(np.ptp(shaft.vertices[:, 0]) - 0.00835) < 1e-4  # 8.35 mm shaft
    assert shaft.meta["wrist_m"] == (0.0107 if tool == "maryland_dissector" else 0.0091)

    def tip_gap(parts):
        jaws = {p.name: p.vertices for p in parts if p.name.startswith("jaw")}
        tips = [v[np.argmin(v[:, 2])] for v in jaws.values()]
        return float(np.linalg.norm(tips[0] - tips[1]))

    assert tip_gap(opened) > tip_gap(closed) + 0.003
    assert opened[0].meta["jaw_deg"] == min(40.0, TOOLS[tool].max_jaw_deg)


def test_suture_needle_and_thread_sizes():
    for seed in range(4):
        n = _gen("suture_needle", seed)[0]
        assert n.meta["arc_length_m"] in (0.026, 0.022, 0.017, 0.036) and n.metallic == 1.0
        t = _gen("suture_thread", seed)[0]
        assert 0.08 <= t.meta["length_m"] <= 0.15 and t.meta["diameter_m"] == pytest.approx(0.0003)


def test_texture_stays_near_its_albedo_and_blood_changes_only_the_texture():
    albedo = (0.45, 0.14, 0.1)
    tex = tissue_texture(np.random.default_rng(0), albedo, 128, params=TextureParams(0.2, 0.0, 0.0, 0.0))
    lin = (tex / 255.0) ** 2.2
    np.testing.assert_allclose(lin.reshape(-1, 3).mean(0), albedo, atol=0.05)
    clean, bloody = _gen("liver", 3), _gen("liver", 3, blood=0.3)
    np.testing.assert_array_equal(clean[0].vertices, bloody[0].vertices)
    red = bloody[0].texture.astype(int)
    stained = (red[..., 0] > 90) & (red[..., 1] < 50)  # BLOOD_RGB is sRGB ~(130, 30, 30)
    assert 0.15 < stained.mean() < 0.45 and not np.array_equal(clean[0].texture, bloody[0].texture)


def _bilinear(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Texture colours (N, 3) at ``uv`` as the renderer samples them: texel centres, row 0 at
    v = 1, GL_REPEAT wrapping (surgical3d.synth.raster)."""
    h, w = tex.shape[:2]
    x, y = uv[:, 0] * w - 0.5, (1 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, x1, y0, y1 = x0 % w, (x0 + 1) % w, y0 % h, (y0 + 1) % h
    t = tex.astype(float)
    return (t[y0, x0] * (1 - fx) + t[y0, x1] * fx) * (1 - fy) + (t[y1, x0] * (1 - fx) + t[y1, x1] * fx) * fy


def _seam_steps(tex: np.ndarray, seed: int) -> np.ndarray:
    """Per point where cube faces meet on a blob: the largest colour step (8-bit levels) between
    the faces' texture samples there."""
    from surgical3d.assets.organs import blob

    part = blob(np.random.default_rng(seed), "b", (0.03, 0.02, 0.015), 0.1, (0.6, 0.35, 0.3), 0.5, texture=tex)
    key = np.round(part.vertices / 1e-9).astype(np.int64)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    steps = []
    for g in np.flatnonzero(count > 1):
        c = _bilinear(tex, part.uv[inv == g])
        steps.append(np.abs(c[1:] - c[0]).max())
    return np.array(steps)


def test_blob_textures_have_no_seams_where_the_cube_faces_meet():
    params = TextureParams(0.3, 0.5, 0.2, 0.1)
    for seed in range(3):
        cube = tissue_texture(np.random.default_rng(seed), (0.6, 0.35, 0.3), 256, params=params, layout="cube")
        square = tissue_texture(np.random.default_rng(seed), (0.6, 0.35, 0.3), 256, params=params)
        steps, old = _seam_steps(cube, seed), _seam_steps(square, seed)
        assert len(steps) > 100
        # Continuous fields: under half a level at most edge points (texel sampling of the thin
        # vessel lines leaves a few larger steps); the square layout (each face a different
        # strip of one 2D pattern) jumps by tens of levels.
        assert np.median(steps) < 1.0 and np.percentile(steps, 95) < 16, (seed, np.percentile(steps, [50, 95]))
        assert np.median(old) > 8


def _wrap_and_row_steps(tex: np.ndarray) -> tuple[float, float]:
    """Mean colour step between a texture's last and first rows, and the largest mean step
    between two neighbouring rows inside it."""
    t = tex.astype(float)
    return float(np.abs(t[0] - t[-1]).mean()), float(np.abs(np.diff(t, axis=0)).mean(axis=(1, 2)).max())


def test_tube_organ_textures_are_as_fine_along_the_tube_as_round_it():
    """A tube organ's texture has round(length / circumference) columns per row (1 to 4): its
    texels span about as much along the tube as round it, where a square texture stretched the
    pattern along a 40 cm bowel ~5 times."""
    import math

    from surgical3d.assets.geometry import TUBE_MAX_ASPECT, tube_profile

    for kind in ("small_bowel", "colon", "stomach"):
        for seed in range(3):
            (part,) = _gen(kind, seed)[:1]
            _, x_ring, _ = tube_profile(part.vertices, part.uv)
            aspect = float(x_ring[-1])
            rows, cols = part.texture.shape[:2]
            assert cols == rows * min(max(round(aspect), 1), TUBE_MAX_ASPECT), (kind, aspect, part.texture.shape)
            # Texel extents on the surface: along = length / cols, round = circumference / rows.
            along_over_round = (2 * aspect / cols) / (2 / rows)
            assert along_over_round <= 1.5 or cols == rows * TUBE_MAX_ASPECT, (kind, seed, along_over_round)
    assert math.isclose(_gen("vessel", 0)[0].texture.shape[1] / _gen("vessel", 0)[0].texture.shape[0], 4.0)


@pytest.mark.parametrize("kind", ["small_bowel", "colon", "stomach", "vessel"])
def test_tube_organs_close_their_rings_without_a_seam(kind):
    for seed in range(4):
        for part in _gen(kind, seed):
            # No triangle reaches back across the texture (the ring's last one used to run from
            # v = (R - 1) / R to 0, squeezing the whole texture into a strip along the tube).
            sides = part.faces[(part.faces < len(part.vertices) - 2).all(1)]  # not the end fans
            span = np.ptp(part.uv[sides, 1], axis=1)
            assert len(sides) > 0.95 * len(part.faces) and span.max() < 0.25, (part.name, span.max())
            # Where the rings close (v = 0 and v = 1 at one position) the renderer's GL_REPEAT
            # blends the texture's last and first rows: periodic in v, they differ no more than
            # neighbouring rows inside it do.
            wrap, rows = _wrap_and_row_steps(part.texture)
            assert wrap <= rows, (part.name, seed, wrap, rows)
    for seed in range(4):  # the square layout's first and last rows are unrelated
        square = tissue_texture(np.random.default_rng(seed), (0.6, 0.35, 0.3), 128, params=TextureParams(0.3, 0.5, 0.2))
        wrap, rows = _wrap_and_row_steps(square)
        assert wrap > 1.5 * rows, (seed, wrap, rows)


def test_tube_profile_and_the_field_shaped_by_it():
    import math

    from surgical3d.assets.geometry import TUBE_FIELD_RADIUS, smooth_field, smooth_field_tube, tube, tube_profile

    # A cone frustum along x, 0.2 m long, radius 0.02 -> 0.01 m: per ring, its u, x by arc
    # length in units of half the largest circumference (so x spans +-0.2 / (2 pi 0.02) = +-5 /
    # pi) and its radius over the largest are known by hand.
    x = np.linspace(0.0, 0.2, 11)
    v, _, uv = tube(np.c_[x, np.zeros(11), np.zeros(11)], np.linspace(0.02, 0.01, 11), 32, uv_seam=True)
    u_ring, x_ring, rho_ring = tube_profile(v, uv)
    a = 5 / math.pi
    np.testing.assert_allclose(u_ring, np.linspace(0, 1, 11), atol=1e-12)
    np.testing.assert_allclose(x_ring, np.linspace(-a, a, 11), atol=1e-9)
    np.testing.assert_allclose(rho_ring, np.linspace(1.0, 0.5, 11), atol=1e-9)
    # The shaped field at a texel is the 3D field at (x, rho cos 2 pi v, rho sin 2 pi v); the
    # texture has round(1.59) = 2 columns per row, so its texels span alike along and round.
    size = 40
    grid = smooth_field_tube(np.random.default_rng(2), size, 5, (1.0, 6.0), profile=(u_ring, x_ring, rho_ring))
    assert grid.shape == (size, 2 * size)
    f = smooth_field(np.random.default_rng(2), 5, (1.0, 6.0))
    for r, c in [(0, 0), (7, 13), (39, 79), (20, 2), (11, 57)]:
        u, vv = (c + 0.5) / (2 * size), 1 - (r + 0.5) / size
        rho = (1.0 - 0.5 * u) * TUBE_FIELD_RADIUS
        p = np.array([[(2 * u - 1) * a, rho * math.cos(2 * math.pi * vv), rho * math.sin(2 * math.pi * vv)]])
        assert grid[r, c] == pytest.approx(float(f(p)[0]), abs=2e-6)  # float32
    # The cylinder of a given aspect: x over [-aspect, aspect]; columns capped at 4 per row.
    cyl = smooth_field_tube(np.random.default_rng(2), size, 5, (1.0, 6.0), aspect=3.0)
    assert cyl.shape == (size, 3 * size)
    for r, c in [(0, 0), (17, 100), (39, 119)]:
        vv = 1 - (r + 0.5) / size
        xc = -3.0 + 6.0 * c / (3 * size - 1)  # linspace(-3, 3, columns)
        p = np.array(
            [[xc, TUBE_FIELD_RADIUS * math.cos(2 * math.pi * vv), TUBE_FIELD_RADIUS * math.sin(2 * math.pi * vv)]]
        )
        assert cyl[r, c] == pytest.approx(float(f(p)[0]), abs=2e-5)
    assert smooth_field_tube(np.random.default_rng(2), size, 5, (1.0, 6.0), aspect=9.0).shape == (size, 4 * size)
    with pytest.raises(ValueError, match="an aspect shapes 'tube' textures only, not 'square' ones"):
        tissue_texture(np.random.default_rng(0), (0.5, 0.3, 0.3), 32, aspect=2.0)
    with pytest.raises(ValueError, match="a profile shapes 'tube' textures only, not 'cube' ones"):
        tissue_texture(np.random.default_rng(0), (0.5, 0.3, 0.3), 32, layout="cube", profile=(u_ring, x_ring, rho_ring))


def test_cube_fields_are_the_3d_field_at_each_texels_cube_point():
    import math

    from surgical3d.assets.geometry import CUBE_FIELD_SCALE, CUBE_INSET, smooth_field, smooth_field_cube

    size = 48
    grid = smooth_field_cube(np.random.default_rng(5), size, 6, (1.0, 4.0))
    f = smooth_field(np.random.default_rng(5), 6, (1.0, 4.0))
    # By hand for a few texels: column c, row r -> (u, v) -> tile (k % 3, k // 3) -> equal-angle
    # parameters -> the point on the face of the cube normal to axis k // 2, sign by k % 2 ->
    # the unit sphere.
    for r, c in [(0, 0), (5, 20), (23, 47), (24, 0), (47, 31), (30, 16)]:
        u, v = (c + 0.5) / size, 1 - (r + 0.5) / size
        col, row = min(int(u * 3), 2), min(int(v * 2), 1)
        k = row * 3 + col
        s = (u * 3 - col - CUBE_INSET) / (1 - 2 * CUBE_INSET)
        t = (v * 2 - row - CUBE_INSET) / (1 - 2 * CUBE_INSET)
        axis, sign = k // 2, (-1.0, 1.0)[k % 2]
        u_ax, v_ax = [i for i in range(3) if i != axis]
        p = np.zeros(3)
        p[axis], p[u_ax], p[v_ax] = sign, math.tan((s - 0.5) * math.pi / 2), math.tan((t - 0.5) * math.pi / 2)
        p /= np.linalg.norm(p)
        assert grid[r, c] == pytest.approx(float(f(p[None] * CUBE_FIELD_SCALE)[0]), abs=2e-6)  # float32
    # Both layouts draw the same values from the generator.
    a, b = np.random.default_rng(1), np.random.default_rng(1)
    tissue_texture(a, (0.5, 0.3, 0.3), 64, layout="cube")
    tissue_texture(b, (0.5, 0.3, 0.3), 64)
    assert a.uniform() == b.uniform()
    with pytest.raises(ValueError, match="layout must be one of \\['cube', 'square', 'tube'\\], got 'sphere'"):
        tissue_texture(a, (0.5, 0.3, 0.3), 64, layout="sphere")


def _cube_trimesh():
    import trimesh

    return trimesh.creation.box(extents=(4.0, 2.0, 1.0))


@pytest.mark.parametrize(
    ("suffix", "units", "expect_m"),
    [
        (".obj", 0.01, (0.04, 0.02, 0.01)),
        (".ply", 0.001, (0.004, 0.002, 0.001)),
        (".stl", 1.0, (4.0, 2.0, 1.0)),
        (".glb", 0.01, (4.0, 1.0, 2.0)),
    ],
)
def test_user_meshes_load_in_metres_z_up(tmp_path, suffix, units, expect_m):
    path = tmp_path / f"organ{suffix}"
    _cube_trimesh().export(path)
    parts = load_mesh(path, units, (0.5, 0.5, 0.5), 0.5)
    v = np.concatenate([p.vertices for p in parts])
    # glTF is metres and +y up by specification: the recipe's units do not apply.
    np.testing.assert_allclose(np.ptp(v, axis=0), expect_m, rtol=1e-6)
    assert abs(v[:, 2].min()) < 1e-12


def test_usd_meshes_honour_meters_per_unit_and_up_axis(tmp_path):
    from pxr import Usd, UsdGeom

    path = tmp_path / "scan.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    m = UsdGeom.Mesh.Define(stage, "/scan")
    tri = _cube_trimesh()
    m.CreatePointsAttr([tuple(map(float, p)) for p in tri.vertices])
    m.CreateFaceVertexCountsAttr([3] * len(tri.faces))
    m.CreateFaceVertexIndicesAttr([int(i) for i in tri.faces.ravel()])
    stage.GetRootLayer().Save()
    v = load_mesh(path, 1.0, (0.5, 0.5, 0.5), 0.5)[0].vertices
    np.testing.assert_allclose(np.ptp(v, axis=0), (0.04, 0.01, 0.02), rtol=1e-6)


def test_bad_user_meshes_are_named(tmp_path):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nnot really\x00\x01")
    with pytest.raises(AssetError) as exc:
        load_mesh(bad, 1.0, (0.5, 0.5, 0.5), 0.5)
    assert str(exc.value).startswith(f"{bad}: ")
    odd = tmp_path / "organ.fbx"
    odd.write_text("x")
    with pytest.raises(AssetError) as exc:
        load_mesh(odd, 1.0, (0.5, 0.5, 0.5), 0.5)
    assert str(exc.value) == (
        f"{odd}: unsupported mesh format '.fbx' (known: ['.glb', '.gltf', '.obj', '.off', "
        "'.ply', '.stl', '.usd', '.usda', '.usdc'])"
    )
    with pytest.raises(AssetError, match="mesh file not found"):
        load_mesh(tmp_path / "nope.obj", 1.0, (0.5, 0.5, 0.5), 0.5)


def test_blood_stains_user_meshes_and_instrument_shafts_but_never_geometry(tmp_path):
    """With blood on, a user mesh (a scanned organ) and the instruments' plastic shafts get blood
    stains in their textures over about the drawn coverage; bare-metal parts and every vertex
    stay as they were."""
    from surgical3d.assets.textures import BLOOD_RGB
    from surgical3d.recipe import loads_recipe
    from surgical3d.synth import draw_sample

    sphere = __import__("trimesh").creation.icosphere(subdivisions=3, radius=2.0)
    sphere.export(tmp_path / "organ.obj")
    text = f"""[render]
width = 64
height = 48
[scene]
template = "empty"
[scene.camera]
working_distance_m = 0.1
min_tissue_fraction = 0.0
max_instrument_fraction = 1.0
[scene.effects]
blood_fraction = BLOOD
blood_coverage = 0.3
[[scene.assets]]
kind = "mesh"
path = "{tmp_path / "organ.obj"}"
units = "cm"
[[scene.assets]]
kind = "instrument"
placement = "near_target"
"""
    wet = draw_sample(loads_recipe(text.replace("BLOOD", "1.0"), path=tmp_path / "r.toml"), 0)
    dry = draw_sample(loads_recipe(text.replace("BLOOD", "0.0"), path=tmp_path / "r.toml"), 0)
    blood_srgb = (BLOOD_RGB ** (1 / 2.2) * 255).astype(int)
    for iw, idry in zip(wet.instances, dry.instances, strict=True):
        for pw, pd in zip(iw.parts, idry.parts, strict=True):
            np.testing.assert_array_equal(pw.vertices, pd.vertices)
            np.testing.assert_array_equal(pw.faces, pd.faces)
            if pw.metallic >= 0.5:
                assert pw.texture is None and pd.texture is None
                continue
            assert pw.texture is not None and pd.texture is None  # neither had a texture before
            # Blood absorbs the green: stained texels are darker in it than the flat albedo; a
            # stain's feathered edge tints, its core is blood's own colour.
            flat = linear_to_srgb8(np.asarray(pw.albedo, np.float32)).astype(int)
            tex = pw.texture.astype(int)
            stained = flat[1] - tex[..., 1] > 8
            share = stained.mean()
            coverage = 0.3 if iw.class_name == "mesh" else 0.15
            assert coverage * 0.7 < share < coverage * 1.6, (iw.class_name, share)
            assert (tex[..., 0] >= tex[..., 1])[stained].all()
            core = tex[..., 1] <= np.quantile(tex[..., 1], 0.25 * coverage)
            assert np.median(np.abs(tex[core] - blood_srgb).max(-1)) < 40, (iw.class_name, tex[core].mean(0))


# --- 1080p shapes (issue 13): tessellation, smooth normals, instrument parts ---------------------

ORGANS_1080 = ("liver", "gallbladder", "kidney", "spleen", "stomach", "small_bowel", "colon", "vessel")


def test_edge_and_sagitta_measures_match_the_analytic_values():
    """edge_px: 1 mm square-on at 8 cm with HFOV 65° at 1920 px is 960 / tan(32.5°) / 0.08 *
    1e-3 = 18.84 px; sagitta_px of a 32-sided cylinder of radius 1 cm with its smooth normals is
    R (1 - cos(pi / 32)) (the outline's distance from the circle) to within 1 %."""
    from surgical3d.assets.geometry import cylinder, edge_px, sagitta_px

    v = np.array([[0.0, 0.0, 0.0], [0.001, 0.0, 0.0], [0.0005, 0.0005, 0.0]])  # longest edge 1 mm
    assert edge_px(v, np.array([[0, 1, 2]])).max() == pytest.approx(960 / np.tan(np.radians(32.5)) / 0.08 * 1e-3)
    assert edge_px(v, np.array([[0, 1, 2]])).max() == pytest.approx(18.8364, abs=1e-3)
    v, f, _ = cylinder(0.01, 0.0, 1e-4, 32)  # a thin ring: its diagonals are as long as its edges
    rho = np.linalg.norm(v[:, :2], axis=1)
    side = f[(rho[f] > 0.005).all(1)]  # not the caps' fans
    n = np.c_[v[:, :2] / np.maximum(rho, 1e-12)[:, None], np.zeros(len(v))]  # the circle's normals
    s = sagitta_px(v, side, n).max() / (960 / np.tan(np.radians(32.5)) / 0.08)
    assert s == pytest.approx(0.01 * (1 - np.cos(np.pi / 32)), rel=0.01)


@pytest.mark.parametrize("kind", ORGANS_1080)
def test_organ_silhouettes_have_no_visible_facets_at_the_design_point(kind):
    """At 8 cm, HFOV 65°, 1920 px wide: the silhouette sagitta (chord off the smooth outline) of
    every edge is at most 6 px (the old meshes: up to 15-47 px), and no edge spans more than 180 px
    (old: up to 780 px)."""
    from surgical3d.assets.geometry import edge_px, sagitta_px

    for seed in range(2):
        for p in _gen(kind, seed):
            sag = sagitta_px(p.vertices, p.faces, p.normals)
            assert sag.max() <= 6, (kind, seed, p.name, sag.max())
            assert edge_px(p.vertices, p.faces).max() <= 180, (kind, seed, p.name)


@pytest.mark.parametrize("kind", ORGANS_1080)
def test_organ_shading_normals_are_smooth(kind):
    """Welded, area-weighted vertex normals: adjacent vertices' normals differ by at most 50°
    (the old kidney folded over at its hilum, 174°; the old tube caps made 90-130° creases)."""
    from surgical3d.assets.geometry import mesh_edges

    for seed in range(2):
        for p in _gen(kind, seed):
            e = mesh_edges(p.faces)
            cos = np.einsum("ij,ij->i", p.normals[e[:, 0]], p.normals[e[:, 1]])
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 50, (kind, seed, p.name)


def test_organ_relief_is_multi_scale():
    """The liver's radial relief has power at the broad and the fine scales: the fine octaves
    (wavelength ~1/10 of the organ) move the surface by 0.1-2 % of its size."""
    from surgical3d.assets.geometry import relief_field

    fine = relief_field(np.random.default_rng(0), ((7, 7.0, 12.0, 0.1),))
    p = np.random.default_rng(1).normal(size=(4000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    values = fine(p)
    assert 0.01 < values.std() < 0.1 and np.abs(values).max() <= 0.1 + 1e-12
    smooth = _gen("liver", 0, deformation=0.0)[0].vertices
    bumpy = _gen("liver", 0, deformation=1.0)[0].vertices
    shift = np.linalg.norm(bumpy - smooth, axis=1) / np.ptp(smooth, axis=0).max()
    assert 0.001 < np.median(shift) < 0.05


@pytest.mark.parametrize("tool", sorted(TOOLS))
def test_instruments_have_endowrist_parts_with_their_materials(tool):
    """Dark insulated shaft (the recipe's albedo, not metal), a stainless band, a polished clevis,
    pulleys and pivot screws at both axes, four cables and polished jaws: every part but the
    shaft metallic, the jaws the shiniest (roughness 0.15), each closed; the band is as wide as the
    shaft and the cables lie on the wrist (every cable vertex within 1 mm of a wrist vertex)."""
    parts = {p.name: p for p in _gen(tool, jaw_deg=20.0, wrist_pitch_deg=25.0, wrist_yaw_deg=-15.0)}
    assert list(parts) == [
        "shaft",
        "band",
        "wrist",
        "pulley_pitch",
        "screw_pitch",
        "pulley_yaw",
        "screw_yaw",
        "cable0",
        "cable1",
        "cable2",
        "cable3",
        "jaw_upper",
        "jaw_lower",
    ]
    assert parts["shaft"].metallic == 0.0 and max(parts["shaft"].albedo) <= 0.1
    for name, p in parts.items():
        assert closed_and_manifold(p.vertices, p.faces), name
        if name != "shaft":
            assert p.metallic == 1.0 and min(p.albedo) >= 0.45 and p.roughness <= 0.4, name
    assert parts["jaw_upper"].roughness == parts["jaw_lower"].roughness == 0.15
    assert np.ptp(parts["band"].vertices[:, 0]) == pytest.approx(0.00835, abs=1e-6)
    wrist = parts["wrist"].vertices
    for k in range(4):
        c = parts[f"cable{k}"].vertices[::7]
        assert np.sqrt(((c[:, None] - wrist[None]) ** 2).sum(-1)).min(1).max() < 1e-3


def test_shapes_are_deterministic_and_use_only_the_given_rng():
    """Same rng state -> identical meshes, and the generators leave the global numpy state alone."""
    state = np.random.get_state()[1].copy()
    for kind in ("liver", "small_bowel", "instrument", "fat"):
        a, b = _gen(kind, 7), _gen(kind, 7)
        for p, q in zip(a, b, strict=True):
            np.testing.assert_array_equal(p.vertices, q.vertices)
            np.testing.assert_array_equal(p.normals, q.normals)
    np.testing.assert_array_equal(np.random.get_state()[1], state)
