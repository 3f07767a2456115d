"""The rasteriser's shading against closed-form radiometry, and what each material and render
switch may change (RGB only, never depth or instance ids)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import make_sample, plane_part, sphere_part

from surgical3d.assets.geometry import cube_sphere
from surgical3d.stereo_rig import look_at_cam2world, make_K
from surgical3d.synth import blackbody_rgb

W, H = 64, 48
K = make_K(50.0, 50.0, 31.5, 23.5)
CAM = look_at_cam2world(np.zeros(3), np.array([0.0, 0.0, -1.0]))


def _srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = x / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _lambert_plane(render_sample, focus: float):
    """A grey plane 5 cm in front, lit by a point light exactly at the lens (no cone within the
    view, no ambient); ior 1 gives F0 = 0, so only the Lambert term remains."""
    D, albedo, candela = 0.05, 0.5, 0.006
    part = plane_part([0, 0, -D], [0, 0, 1], size=0.2, albedo=(albedo,) * 3)
    part.ior, part.roughness = 1.0, 1.0
    s = make_sample([[part]], K, CAM, W=W, H=H)
    s.light.update(
        {
            "candela": candela,
            "offset_m": 0.0,
            "cone_angle_deg": 89.0,
            "softness": 0.0,
            "ambient": 0.0,
            "falloff_exponent": focus,
        }
    )
    _, eyes = render_sample(s)
    # Off-axis angle of each pixel's ray: the light shines along the optical axis.
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    cos_t = 1.0 / np.sqrt(1 + ((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2)
    # L = I cos^n / d^2 * cos(incidence) * albedo / pi, with d = D / cos and incidence = cos.
    color = np.asarray(blackbody_rgb(6500.0))
    expected = candela * albedo / math.pi * cos_t[..., None] ** (focus + 3) / D**2 * color
    return eyes["left"], expected


@pytest.mark.parametrize("focus", [0.0, 3.0])
def test_lambert_plane_follows_inverse_square_and_cos_n_falloff(render_sample, focus):
    eye, expected = _lambert_plane(render_sample, focus)
    assert expected.max() < 1.0 and expected.min() > 0.05  # neither clipped nor black
    got = _srgb_to_linear(eye.rgb.astype(float))
    # One 8-bit sRGB step is < 1 % of the linear value at these levels.
    np.testing.assert_allclose(got, expected, rtol=0.012, atol=1.5e-3)
    np.testing.assert_allclose(eye.depth_m, 0.05, rtol=1e-5)  # and the light changed no depth


def test_cos_n_falloff_darkens_only_off_axis_and_changes_no_depth(render_sample):
    flat, _ = _lambert_plane(render_sample, 0.0)
    focused, _ = _lambert_plane(render_sample, 4.0)
    np.testing.assert_array_equal(flat.depth_m, focused.depth_m)
    np.testing.assert_array_equal(flat.instances, focused.instances)
    centre = (slice(22, 26), slice(30, 34))
    assert np.abs(flat.rgb[centre].astype(int) - focused.rgb[centre]).max() <= 1
    assert focused.rgb[0, 0].max() < flat.rgb[0, 0].max() - 10


def _sphere(render_sample, clearcoat: float):
    Wc, Hc = 160, 120  # fine enough to sample the coat's narrow highlight
    part = sphere_part([0, 0, -0.06], 0.015, albedo=(0.45, 0.12, 0.1))
    part.roughness, part.clearcoat, part.clearcoat_roughness, part.ior = 0.6, clearcoat, 0.15, 1.4
    s = make_sample([[part]], make_K(125.0, 125.0, 79.5, 59.5), CAM, W=Wc, H=Hc)
    s.light.update({"offset_m": 0.004, "ambient": 0.02, "candela": 0.004})
    return render_sample(s)[1]["left"]


def test_wet_clear_coat_adds_a_sharp_highlight_and_changes_no_geometry(render_sample):
    dry = _sphere(render_sample, 0.0)
    wet = _sphere(render_sample, 1.0)
    np.testing.assert_array_equal(dry.depth_m, wet.depth_m)
    np.testing.assert_array_equal(dry.instances, wet.instances)
    gain = wet.rgb.astype(int).sum(-1) - dry.rgb.astype(int).sum(-1)
    assert dry.rgb.max() < 200 and wet.rgb.max() == 255
    assert 4 <= (gain > 60).sum() < 100  # the coat lobe's small, sharp highlight
    # Elsewhere the coat only takes its Fresnel share (F0 ~0.03) of the light off the base.
    on = dry.instances > 0
    assert -10 <= np.median(gain[on]) <= 0


def test_antialiasing_changes_only_rgb_and_mostly_at_outlines(renderer_factory, tmp_path):
    from surgical3d.synth import StageRenderer, build_stage, stage_cameras, stage_to_scene

    part = sphere_part([0.004, 0, -0.06], 0.015, albedo=(0.5, 0.4, 0.3))
    stage = build_stage(make_sample([[part], [plane_part([0, 0, -0.1], [0, 0, 1], 0.3)]], K, CAM, W=W, H=H), tmp_path)
    scene, cams = stage_to_scene(stage), stage_cameras(stage)
    renderer_factory(W, H)  # the process's context, with the tests' backend
    sharp = StageRenderer(W, H, antialias=False).render_scene(scene, cams)["left"]
    smooth = StageRenderer(W, H, antialias=True).render_scene(scene, cams)["left"]
    np.testing.assert_array_equal(sharp.depth_m, smooth.depth_m)
    np.testing.assert_array_equal(sharp.instances, smooth.instances)
    ids = np.pad(sharp.instances, 1, mode="edge")
    edge = np.zeros((H, W), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            edge |= ids[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W] != sharp.instances
    diff = np.abs(sharp.rgb.astype(int) - smooth.rgb).max(-1)
    assert diff[edge].mean() > 5 * max(diff[~edge].mean(), 0.1)
    assert np.percentile(diff[~edge], 99) <= 3


def test_textures_from_memory_render_exactly_like_their_files(renderer_factory, tmp_path):
    from surgical3d.assets import tissue_texture
    from surgical3d.synth import build_stage

    part = plane_part([0, 0, -0.05], [0, 0, 1], size=0.1)
    part.texture = tissue_texture(np.random.default_rng(0), (0.6, 0.3, 0.3), 64)
    s = make_sample([[part]], K, CAM, W=W, H=H)
    r = renderer_factory(W, H)
    from_files = r.render_stage(build_stage(s, tmp_path / "files"))["left"]
    textures: dict = {}
    in_memory = r.render_stage(build_stage(s, tmp_path / "mem", textures=textures), textures)["left"]
    assert len(textures) == 1 and not any((tmp_path / "mem").iterdir())
    np.testing.assert_array_equal(from_files.rgb, in_memory.rgb)
    assert from_files.rgb.std() > 3  # the texture shows


# --------------------------------------------------------------------------------------------
# Procedural tissue shading and the camera head (issue 13)

SHADED = {"profile": 1.0, "detail": 1.0, "bump": 1.0, "subsurface": 1.0, "detail_offset": [1.0, 2.0, 3.0]}


def _tissue_scene(shading, D=0.05, light=None, W_=W, H_=H):
    """A sphere in front of a plane, instance 1 carrying the ``shading`` record (None: none)."""
    sphere = sphere_part([0.004, 0, -D], 0.012, albedo=(0.6, 0.25, 0.28))
    plane = plane_part([0, 0, -D - 0.03], [0, 0, 1], 0.3, albedo=(0.6, 0.25, 0.28))
    for p in (sphere, plane):
        p.clearcoat, p.clearcoat_roughness, p.ior = 1.0, 0.05, 1.4
    s = make_sample([[sphere], [plane]], K, CAM, W=W_, H=H_)
    s.params = {"instances": [{"id": 1, "shading": shading}, {"id": 2, "shading": shading}]} if shading else {}
    s.light.update(light or {})
    return s


def _detail(rgb: np.ndarray) -> float:
    """Mean |Laplacian| / mean grey (the realism benchmark's band-pass detail, at this size)."""
    import cv2

    g = rgb.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    lap = np.abs(cv2.Laplacian(g, cv2.CV_32F, ksize=1))[2:-2, 2:-2]
    return float(lap.mean() / g[2:-2, 2:-2].mean())


def test_procedural_shading_changes_rgb_only_never_depth_or_ids(render_sample):
    _, plain = render_sample(_tissue_scene(None))
    _, shaded = render_sample(_tissue_scene(SHADED))
    _, other = render_sample(_tissue_scene(dict(SHADED, detail_offset=[5.0, 6.0, 7.0], bump=2.0)))
    for eye in ("left", "right"):
        for e in (shaded, other):
            np.testing.assert_array_equal(plain[eye].depth_m, e[eye].depth_m)
            np.testing.assert_array_equal(plain[eye].instances, e[eye].instances)
        assert np.abs(plain[eye].rgb.astype(int) - shaded[eye].rgb).mean() > 2
        assert np.abs(shaded[eye].rgb.astype(int) - other[eye].rgb).mean() > 1


def test_detail_reaches_the_pixel_scale_at_any_distance(render_sample):
    """Texture-free surfaces get fine structure from the shader at 2 cm and at 12 cm alike (the
    noise lives in object metres, so a close view shows finer octaves, not magnified texels)."""

    def plane(D, shading):
        part = plane_part([0, 0, -D], [0.2, 0, 1], size=0.5, albedo=(0.6, 0.25, 0.28))
        s = make_sample([[part]], K, CAM, W=W, H=H)
        s.params = {"instances": [{"id": 1, "shading": shading}]} if shading else {}
        s.light.update({"candela": 0.01 * (D / 0.05) ** 2, "ambient": 0.0})
        return render_sample(s)[1]["left"].rgb

    for D in (0.02, 0.12):
        assert _detail(plane(D, None)) < 0.02, D
        assert _detail(plane(D, SHADED)) > 0.06, D


def test_same_stage_renders_the_same_bytes(render_sample):
    _, a = render_sample(_tissue_scene(SHADED, light={"auto_exposure_target": 0.18}))
    _, b = render_sample(_tissue_scene(SHADED, light={"auto_exposure_target": 0.18}))
    for eye in ("left", "right"):
        np.testing.assert_array_equal(a[eye].rgb, b[eye].rgb)
        assert a[eye].gain == b[eye].gain


def test_auto_exposure_gain_follows_its_rules():
    from surgical3d.synth.render import auto_exposure_gain

    flat = np.full((30, 40, 3), 0.5, np.float32)
    assert auto_exposure_gain(flat, 0.2, peak=4.0) == pytest.approx(0.4, rel=1e-6)
    assert auto_exposure_gain(flat, 0.2, peak=4.0, compensation_ev=1.0) == pytest.approx(0.8, rel=1e-6)
    # Highlight protection: the 98th percentile is put at the peak level, not above it.
    assert auto_exposure_gain(flat, 0.6, peak=0.5) == pytest.approx(1.0, rel=1e-6)
    # Limits: a black frame gets the largest gain, a blinding one the smallest.
    assert auto_exposure_gain(np.zeros((8, 8, 3), np.float32), 0.2, range_ev=3.0) == 8.0
    assert auto_exposure_gain(np.full((8, 8, 3), 1e4, np.float32), 0.2, range_ev=3.0) == 0.125


def _grey_plane(render_sample, light):
    part = plane_part([0, 0, -0.05], [0, 0, 1], size=0.2, albedo=(0.5, 0.5, 0.5))
    part.ior, part.roughness = 1.0, 1.0
    s = make_sample([[part]], K, CAM, W=W, H=H)
    s.light.update({"offset_m": 0.0, "cone_angle_deg": 89.0, "softness": 0.0, "ambient": 0.0, **light})
    return render_sample(s)[1]


def test_auto_exposure_meters_a_blown_out_frame_to_its_target_in_both_eyes(render_sample):
    fixed = _grey_plane(render_sample, {"candela": 0.2})
    assert (fixed["left"].rgb >= 250).all()  # 30x the light: every pixel clipped
    ae = {"candela": 0.2, "auto_exposure_target": 0.18, "auto_exposure_peak": 4.0}
    auto = _grey_plane(render_sample, ae)
    brighter = _grey_plane(render_sample, {**ae, "exposure_ev": 1.0})
    L = auto["left"]
    assert L.gain == auto["right"].gain and 0.005 < L.gain < 0.05
    assert brighter["left"].gain == pytest.approx(2 * L.gain, rel=1e-6)  # the offset is relative to AE
    lin = _srgb_to_linear(L.rgb.astype(float)) @ np.array([0.2126, 0.7152, 0.0722])
    u, v = np.meshgrid(np.arange(W) - (W - 1) / 2, np.arange(H) - (H - 1) / 2)
    wgt = np.exp(-0.5 * (u**2 + v**2) / ((W**2 + H**2) / 4 * 0.4**2))
    assert (lin * wgt).sum() / wgt.sum() == pytest.approx(0.18, rel=0.05)  # metered at 1/8 size
    np.testing.assert_array_equal(L.depth_m, fixed["left"].depth_m)
    np.testing.assert_array_equal(L.instances, fixed["left"].instances)


def test_white_balance_makes_a_grey_card_grey_under_a_warm_light(render_sample):
    warm = {"candela": 0.004, "color_temperature_k": 3000.0}
    raw = _grey_plane(render_sample, warm)["left"].rgb[20:28, 28:36].reshape(-1, 3).mean(0)
    balanced = _grey_plane(render_sample, {**warm, "white_balance": 1.0})["left"].rgb[20:28, 28:36]
    bal = balanced.reshape(-1, 3).mean(0)
    assert raw[0] - raw[2] > 60  # orange
    assert np.abs(bal - bal[1]).max() <= 1.0  # neutral to an 8-bit step
    off = _grey_plane(render_sample, {**warm, "white_balance": 1.0, "white_balance_error_b": 0.2})["left"]
    assert off.rgb[20:28, 28:36, 2].mean() > bal[2] + 5  # the residual error tints blue


def test_field_stop_blacks_out_the_corners_only():
    from surgical3d.synth.effects import field_stop

    img = np.full((48, 64, 3), 200, np.uint8)
    out = field_stop(img, 0.8)
    assert out[0, 0].max() == 0 and out[-1, -1].max() == 0
    assert np.all(out[14:34, 22:42] == 200)
    assert field_stop(img, 0.0) is img


def test_sensor_noise_grows_with_the_square_root_of_the_gain():
    from surgical3d.synth import apply_effects

    img = np.full((200, 200, 3), 128, np.uint8)
    params = {"noise_std": 0.01, "noise_seed": 3}
    s1 = apply_effects(img, K, params, 0).astype(float).std()
    s4 = apply_effects(img, K, params, 0, gain=4.0).astype(float).std()
    assert s1 == pytest.approx(2.55, rel=0.1) and s4 == pytest.approx(2 * s1, rel=0.1)


def test_shading_and_camera_head_travel_through_the_usd_stage(tmp_path):
    from surgical3d.synth import build_stage, stage_cameras, stage_to_scene, validate_stage

    s = _tissue_scene(SHADED, light={"auto_exposure_target": 0.15, "white_balance": 1.0, "exposure_ev": 0.5})
    stage = build_stage(s, tmp_path)
    assert validate_stage(stage) == []
    mats = [m.material for m in stage_to_scene(stage).meshes]
    assert all(m.procedural for m in mats)
    assert mats[0].detail == pytest.approx((0.4, 0.4, 0.2)) and mats[0].detail_offset == (1.0, 2.0, 3.0)
    cam = stage_cameras(stage)["left"]
    assert cam["auto_exposure_target"] == pytest.approx(0.15) and cam["exposure_compensation_ev"] == 0.5
    assert cam["white_balance"][1] == 1.0
    light = stage.GetPrimAtPath("/World/Rig/light").GetAttribute("inputs:exposure").Get()
    assert light == 0.0  # with auto exposure the drawn offset is the camera's, not the light's


def test_meshes_out_of_view_are_skipped_and_change_no_pixel(render_sample, monkeypatch):
    """The rasteriser drops a mesh whose bounding box lies wholly beyond one clip plane (behind
    the camera, beside the view, past the far plane): every byte of RGB, depth and ids equals a
    render that draws every mesh, and a mesh across the border of the view is kept."""
    from surgical3d.synth import raster

    half_w = 31.5 / 50.0 * 0.05  # the view's half-width at 5 cm
    parts = [
        sphere_part([0.0, 0.0, -0.05], 0.01),  # in view
        sphere_part([half_w, 0.0, -0.05], 0.008),  # across the border
        sphere_part([0.0, 0.0, 0.05], 0.01),  # behind the camera
        sphere_part([0.5, 0.0, -0.05], 0.01),  # beside the view
        sphere_part([0.0, 0.0, -50.0], 0.01),  # past the far plane
    ]
    sample = make_sample([[p] for p in parts], K, CAM, W=W, H=H)
    culling = raster.Rasterizer._near_first
    kept: list[int] = []

    def spy(items, world2cam, P):
        out = culling(items, world2cam, P)
        kept.append(len(out))
        return out

    def keep_all(items, world2cam, P):
        z = [float(world2cam[2, :3] @ it["centre"] + world2cam[2, 3]) for it in items]
        return [items[k] for k in np.argsort(z, kind="stable")]

    monkeypatch.setattr(raster.Rasterizer, "_near_first", staticmethod(spy))
    _, culled = render_sample(sample)
    monkeypatch.setattr(raster.Rasterizer, "_near_first", staticmethod(keep_all))
    _, full = render_sample(sample)
    assert kept and set(kept) == {2}, kept
    for eye in ("left", "right"):
        np.testing.assert_array_equal(culled[eye].rgb, full[eye].rgb)
        np.testing.assert_array_equal(culled[eye].depth_m, full[eye].depth_m)
        np.testing.assert_array_equal(culled[eye].instances, full[eye].instances)
        assert set(np.unique(full[eye].instances)) == {0, 1, 2}


def _pooled_plane(film_rgba, wet_half: bool, shading=SHADED):
    """A procedurally shaded plane 5 cm in front, its x < 0 half under a pool of ``film_rgba``."""
    part = plane_part([0, 0, -0.05], [0, 0, 1], size=0.06, n=24, albedo=(0.6, 0.25, 0.28))
    part.clearcoat, part.clearcoat_roughness, part.ior = 0.3, 0.1, 1.4
    if wet_half:
        part.film = (part.vertices[:, 0] < 0).astype(np.float32)
        part.film_color = film_rgba
    s = make_sample([[part]], K, CAM, W=160, H=120)
    s.K_left = s.K_right = make_K(125.0, 125.0, 79.5, 59.5)
    s.params = {"instances": [{"id": 1, "shading": shading}]}
    s.light.update({"offset_m": 0.0, "ambient": 0.05})
    return s


def test_pooled_fluid_colours_and_levels_only_its_pixels_and_changes_no_geometry(render_sample):
    from surgical3d.assets.fluids import film_color

    _, dry = render_sample(_pooled_plane(None, False))
    _, blood = render_sample(_pooled_plane(film_color(1.0), True))
    _, clear = render_sample(_pooled_plane(film_color(0.0), True))
    for eye in ("left", "right"):
        for e in (blood, clear):
            np.testing.assert_array_equal(dry[eye].depth_m, e[eye].depth_m)
            np.testing.assert_array_equal(dry[eye].instances, e[eye].instances)
    # Where the pool lies in the image: each pixel's ray meets the plane z = -0.05 at world x.
    d, b, c = (e["left"].rgb.astype(float) for e in (dry, blood, clear))
    v, u = np.mgrid[0:120, 0:160]
    rays = np.stack([(u - 79.5) / 125.0, (v - 59.5) / 125.0, np.ones_like(u, float)], -1) @ CAM[:3, :3].T
    x = rays[..., 0] * (-0.05 / rays[..., 2])
    on = dry["left"].depth_m > 0
    wet, dry_px = on & (x < -0.002), on & (x > 0.002)
    assert wet.sum() > 4000 and dry_px.sum() > 4000
    # Blood darkens the pooled half, its green most (haemoglobin): in linear light; the dry half
    # is untouched. (The head-on light's specular, the same on both, keeps the ratios moderate.)
    bl, dl = _srgb_to_linear(b[wet]).mean(0), _srgb_to_linear(d[wet]).mean(0)
    assert bl[1] < 0.3 * dl[1] and bl[0] / bl[1] > 1.3 * dl[0] / dl[1], (bl, dl)
    assert np.abs(b[dry_px] - d[dry_px]).max() <= 1
    # Clear irrigation keeps the colour but levels the relief: with relief the only fine structure
    # (no colour detail), far less of it shows under the pool.
    assert abs(c[wet].mean() - d[wet].mean()) < 0.15 * d[wet].mean()
    relief_only = dict(SHADED, detail=0.0)
    _, rd = render_sample(_pooled_plane(None, False, relief_only))
    _, rc = render_sample(_pooled_plane(film_color(0.0), True, relief_only))
    lap = [np.abs(laplacian(e["left"].rgb.astype(float)))[wet[1:-1, 1:-1]].mean() for e in (rd, rc)]
    assert lap[1] < 0.6 * lap[0], lap


def laplacian(rgb: np.ndarray) -> np.ndarray:
    """The 4-neighbour Laplacian of the grey image, inner pixels."""
    g = rgb @ np.array([0.2126, 0.7152, 0.0722])
    return g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:] - 4 * g[1:-1, 1:-1]


def test_pooled_fluid_travels_through_the_usd_stage(tmp_path):
    from surgical3d.assets.fluids import film_color
    from surgical3d.synth import build_stage, stage_to_scene, validate_stage

    s = _pooled_plane(film_color(0.7), True)
    part = s.instances[0].parts[0]
    part.film = np.linspace(0, 1, len(part.vertices)).astype(np.float32)
    stage = build_stage(s, tmp_path)
    assert validate_stage(stage) == []
    (mesh,) = stage_to_scene(stage).meshes
    np.testing.assert_array_equal(mesh.film, part.film[part.faces.ravel()])  # per corner
    np.testing.assert_allclose(mesh.material.film_color, film_color(0.7), rtol=1e-6)
    # A dry mesh carries neither the primvar nor the colour.
    (dry,) = stage_to_scene(build_stage(_pooled_plane(None, False), tmp_path / "dry")).meshes
    assert dry.film is None and dry.material.film_color == (1.0, 1.0, 1.0, 0.0)


def test_outward_closed_tells_which_meshes_may_cull_their_backs():
    from surgical3d.assets.geometry import outward_closed

    v, f, _ = cube_sphere(8)  # seams: welded before the check
    assert outward_closed(v, f)
    assert not outward_closed(v, f[:, ::-1])  # wound inward: negative volume
    assert not outward_closed(v, f[1:])  # a hole
    assert not outward_closed(v, np.concatenate([f, f[:1]]))  # a face twice
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert not outward_closed(v, flipped)  # one face wound against its neighbours
    p = plane_part([0, 0, -0.05], [0, 0, 1], 0.1, n=4)
    assert not outward_closed(p.vertices, p.faces)  # a sheet


def _sphere_stage(tmp_path, centre, double_sided: bool | None):
    """A closed sphere (outward) in a stage, its doubleSided authored as given (None: not)."""
    from pxr import UsdGeom

    from surgical3d.synth import build_stage

    s = make_sample([[sphere_part(centre, 0.02)]], K, CAM, W=W, H=H)
    stage = build_stage(s, tmp_path / str(double_sided))
    (mesh,) = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert mesh.GetDoubleSidedAttr().Get() is False  # the writer found it closed and outward
    if double_sided is None:
        mesh.GetDoubleSidedAttr().Clear()
    else:
        mesh.GetDoubleSidedAttr().Set(double_sided)
    return stage


def test_single_sided_solids_render_the_same_pixels_and_cull_only_their_backs(renderer_factory, tmp_path):
    from surgical3d.synth import stage_to_scene

    ren = renderer_factory(W, H)
    outside = {ds: ren.render_stage(_sphere_stage(tmp_path, [0, 0, -0.06], ds)) for ds in (False, True, None)}
    assert [m.double_sided for m in stage_to_scene(_sphere_stage(tmp_path / "r", [0, 0, -0.06], None)).meshes] == [True]
    for eye in ("left", "right"):
        for ds in (True, None):
            a, b = outside[False][eye], outside[ds][eye]
            np.testing.assert_array_equal(a.instances, b.instances)
            # Only where a silhouette sliver of front face snaps away in the rasteriser's fixed
            # point does a two-sided pass show the back face beside it, a hair farther.
            diff = a.depth_m != b.depth_m
            assert diff.sum() <= 3, diff.sum()
            np.testing.assert_allclose(a.depth_m, b.depth_m, rtol=5e-3)
            assert not (a.rgb != b.rgb).any(-1)[~diff].any()
        assert (outside[False][eye].instances == 1).mean() > 0.2
    # From inside the sphere only its back faces face the camera: culled when single-sided.
    inside = {ds: ren.render_stage(_sphere_stage(tmp_path / "in", [0, 0, 0], ds))["left"] for ds in (False, True)}
    assert (inside[True].instances == 1).all() and not inside[False].instances.any()
