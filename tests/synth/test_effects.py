"""Endoscope artefacts, each against an analytic truth: the vignetting gain's cos^4 closed form,
the drawn noise std, the drawn blur length, angle and radius, smoke's blend by its density,
JPEG's PSNR at its quality; RGB only (depth and ids pass through untouched); deterministic per
(params, eye), with different noise in the two eyes; off means identity."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from surgical3d import dataset, stereo_rig
from surgical3d.recipe import loads_recipe
from surgical3d.synth import EyeRender, draw_sample, effects, synthetic_row

K = stereo_rig.make_K(60.0, 60.0, 31.5, 23.5)


def _img(seed=0):
    rng = np.random.default_rng(seed)
    img = np.full((48, 64, 3), 120, np.uint8)
    img[10:20, 10:30] = 250  # a highlight
    return np.clip(img + rng.integers(-10, 10, img.shape), 0, 255).astype(np.uint8)


def _smooth(h=96, w=128):
    """A smooth image with different content in each channel (so an RGB / BGR swap shows)."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack(
        [
            120 + 60 * np.sin(x / 9.0) * np.cos(y / 7.0),
            100 + 50 * np.sin((x + y) / 11.0),
            90 + 40 * np.cos(x / 5.0 - y / 13.0),
        ],
        -1,
    ).astype(np.uint8)


def _point(size=41, value=1000.0):
    img = np.zeros((size, size, 3), np.float32)
    img[size // 2, size // 2] = value
    return img


ALL_ON = {
    "vignetting": 0.4,
    "noise_std": 0.02,
    "noise_seed": 7,
    "motion_blur_px": 4.0,
    "motion_blur_angle_deg": 30.0,
    "defocus_px": 1.5,
    "smoke_density": 0.3,
    "smoke_seed": 3,
    "specular_bloom": 0.5,
    "compression_quality": 50.0,
    "vignette_offset_y": -0.1,
}


def test_all_off_is_the_identity_and_old_records_still_work():
    img = _img()
    off = {k: 0.0 for k in ALL_ON} | {"noise_seed": 1, "smoke_seed": 1}
    np.testing.assert_array_equal(effects.apply_effects(img, K, off, 0), img)
    np.testing.assert_array_equal(
        effects.apply_effects(img, K, {"vignetting": 0.0, "noise_std": 0.0, "noise_seed": 0}, 1), img
    )


def test_all_on_is_deterministic_per_eye_and_leaves_its_input_alone():
    img = _img()
    before = img.copy()
    a = effects.apply_effects(img, K, ALL_ON, 0)
    assert a.dtype == np.uint8 and a.shape == img.shape
    np.testing.assert_array_equal(img, before)  # the rendered RGB is not modified in place
    b = effects.apply_effects(img, K, ALL_ON, 1)
    # Same (params, eye) -> same bytes, whatever ran in between (no hidden state).
    assert effects.apply_effects(img, K, ALL_ON, 0).tobytes() == a.tobytes()
    assert effects.apply_effects(img, K, dict(ALL_ON), 1).tobytes() == b.tobytes()
    assert not np.array_equal(a, b)  # noise differs per eye
    assert not np.array_equal(a, effects.apply_effects(img, K, ALL_ON | {"noise_seed": 8}, 0))


# -- vignetting ---------------------------------------------------------------------------------


def _cos4(u, v, K, cy):
    """cos^4 of the angle between pixel (u, v)'s ray and the optical axis through (cx, cy)."""
    x, y = (u - K[0, 2]) / K[0, 0], (v - cy) / K[1, 1]
    return math.cos(math.atan(math.hypot(x, y))) ** 4


@pytest.mark.parametrize("offset_y", [0.0, -0.25])
def test_vignetting_gain_is_one_at_the_principal_point_and_the_closed_form_at_the_corners(offset_y):
    # Principal point on a pixel centre and off the image centre, so the four corners differ.
    Kv = stereo_rig.make_K(50.0, 55.0, 20.0, 16.0)
    W, H, s = 64, 48, 0.4
    g = effects.vignette_gain(Kv, W, H, s, offset_y)
    cy = 16.0 + offset_y * H
    corners = [(0, 0), (W - 1, 0), (0, H - 1), (W - 1, H - 1)]
    # Documented rule: 1 - s at the farthest corner, cos^4 in between: g = 1 - s (1 - f) / (1 - f_far).
    f_far = min(_cos4(u, v, Kv, cy) for u, v in corners)
    for u, v in corners:
        expected = 1 - s * (1 - _cos4(u, v, Kv, cy)) / (1 - f_far)
        assert g[v, u] == pytest.approx(expected, abs=1e-6), (u, v)
    assert g.min() == pytest.approx(1 - s, abs=1e-6)
    if offset_y == 0.0:
        assert g[16, 20] == pytest.approx(1.0, abs=1e-6) and g.max() == g[16, 20]
    else:  # the bright spot sits at cy + offset_y * H = row 4
        assert g[4, 20] == pytest.approx(1.0, abs=1e-6) and g.max() == g[4, 20]
    # Applied to a flat grey image it is exactly that gain, rounded to 8 bits.
    flat = np.full((H, W, 3), 200, np.uint8)
    out = effects.apply_effects(flat, Kv, {"vignetting": s, "vignette_offset_y": offset_y}, 0)
    np.testing.assert_array_equal(out[..., 1], np.round(200 * g).astype(np.uint8))
    assert (out == out[..., :1]).all()  # grey stays grey


def test_vignetting_darkens_corners_about_its_offset_centre():
    img = np.full((48, 64, 3), 200, np.uint8)
    out = effects.vignette(img, K, 0.5)
    assert out[0, 0, 0] == pytest.approx(100, abs=1) and out[23, 31, 0] > 199
    shifted = effects.vignette(img, K, 0.5, offset_y=-0.2)
    assert shifted[13, 31, 0] > shifted[33, 31, 0]  # the bright spot moved up


# -- sensor noise -------------------------------------------------------------------------------


@pytest.mark.parametrize("std", [0.01, 0.03])
def test_sensor_noise_has_the_drawn_std_zero_mean_and_differs_between_the_eyes(std):
    grey = np.full((240, 320, 3), 128, np.uint8)
    rec = {"noise_std": std, "noise_seed": 11}
    left = effects.apply_effects(grey, K, rec, 0).astype(np.float64) - 128
    right = effects.apply_effects(grey, K, rec, 1).astype(np.float64) - 128
    sigma = std * 255
    # Rounding to 8 bits adds a uniform error of variance 1/12.
    expected = math.sqrt(sigma**2 + 1 / 12)
    for n in (left, right):
        assert n.std() == pytest.approx(expected, rel=0.02)
        assert abs(n.mean()) < 0.05
        assert np.abs(n).max() <= 3.0 * sigma + 1  # the quantile table's tails stop at ~2.9 sigma
        for c in range(3):  # every channel, not just one, gets the noise ...
            assert n[..., c].std() == pytest.approx(expected, rel=0.03)
        # ... its own: a sensor's photosites are independent (not one grey noise for all three).
        assert abs(np.corrcoef(n[..., 0].ravel(), n[..., 1].ravel())[0, 1]) < 0.02
    # The two eyes' noise is independent: no correlation beyond sampling error (~1 / sqrt(N)).
    assert abs(np.corrcoef(left.ravel(), right.ravel())[0, 1]) < 0.01


# -- motion blur --------------------------------------------------------------------------------


def test_motion_blur_along_a_row_spreads_a_point_evenly_over_the_drawn_length():
    out = effects.motion_blur(_point(), 7.0, 0.0)[..., 0]
    lit = np.argwhere(out > 1e-3)
    assert set(lit[:, 0]) == {20}  # one row
    assert sorted(lit[:, 1]) == list(range(17, 24))  # 7 pixels centred on the point
    np.testing.assert_allclose(out[20, 17:24], 1000 / 7, rtol=1e-5)
    vertical = effects.motion_blur(_point(), 7.0, 90.0)[..., 0]
    np.testing.assert_allclose(vertical, out.T, atol=1e-3)


@pytest.mark.parametrize(("length", "angle"), [(9.0, 30.0), (12.5, 120.0), (6.0, 75.0)])
def test_motion_blur_spreads_a_point_into_a_line_of_the_drawn_length_and_angle(length, angle):
    out = effects.motion_blur(_point(), length, angle)[..., 0]
    assert out.sum() == pytest.approx(1000, rel=1e-5)  # energy is kept
    lit = np.argwhere(out > 1e-3)[:, ::-1] - 20.0  # (x, y) about the point, y down
    d = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
    along = lit @ d
    across = lit @ np.array([-d[1], d[0]])
    # Every lit pixel is a rounded point of the segment: within half a pixel per axis.
    assert np.abs(across).max() <= math.sqrt(0.5) + 1e-9
    assert along.max() == pytest.approx(length / 2, abs=math.sqrt(0.5))
    assert along.min() == pytest.approx(-length / 2, abs=math.sqrt(0.5))


# -- defocus ------------------------------------------------------------------------------------


@pytest.mark.parametrize("radius", [1.5, 3.0, 4.2])
def test_defocus_spreads_a_point_into_a_disk_of_the_drawn_radius(radius):
    out = effects.defocus(_point(), radius)[..., 0]
    assert out.sum() == pytest.approx(1000, rel=1e-5)
    y, x = np.mgrid[0:41, 0:41]
    r = np.hypot(x - 20, y - 20)
    assert (out[r >= radius + 0.5] == 0).all()  # nothing outside the disk
    inner = out[r <= radius - 0.5]
    np.testing.assert_allclose(inner, inner.max(), rtol=1e-6)  # flat inside it
    assert inner.max() == pytest.approx(1000 / (math.pi * radius**2), rel=0.12)  # disk area pi r^2


def test_blurs_keep_mean_brightness_and_flat_images_flat():
    img = _img()
    for out in (effects.motion_blur(img, 5.0, 45.0), effects.defocus(img, 2.0)):
        assert abs(out.mean() - img.mean()) < 1.0 and out.std() < img.std()
    flat = np.full((48, 64, 3), 137, np.uint8)
    for out in (effects.motion_blur(flat, 6.3, 33.0), effects.defocus(flat, 2.7)):
        np.testing.assert_allclose(out, 137, atol=1e-3)


# -- smoke --------------------------------------------------------------------------------------


def _smoke_alpha(v, density, seed=5):
    """Per-pixel, per-channel opacity recovered from smoke on a flat image of value v:
    out = v (1 - a) + smoke_rgb * level * a, level = 0.3 + 0.7 v / 255 (lit like the scene)."""
    flat = np.full((48, 64, 3), v, np.uint8)
    out = effects.smoke(flat, density, seed).astype(np.float64)
    target = np.array([205.0, 200.0, 195.0]) * (0.3 + 0.7 * v / 255)
    return (out - v) / (target - v)


@pytest.mark.parametrize("v", [20, 90])
def test_smoke_blends_toward_its_lit_colour_by_the_drawn_density(v):
    d = 0.3
    a = _smoke_alpha(v, d)
    np.testing.assert_allclose(a[..., 0], a[..., 1], atol=1e-4)  # one opacity for all channels
    np.testing.assert_allclose(a[..., 0], a[..., 2], atol=1e-4)
    # The opacity is density x (0.65 + 0.35 field) with the field in [-1, 1]: in [0.3 d, d].
    assert a.min() >= 0.3 * d - 1e-4 and a.max() <= d + 1e-4
    assert a.max() - a.min() > 0.1 * d  # uneven ...
    assert np.abs(np.diff(a[..., 0], axis=1)).max() < 0.02  # ... but low-frequency
    # Twice the density, twice the opacity (no clipping below 1).
    np.testing.assert_allclose(_smoke_alpha(v, 2 * d), 2 * a, atol=1e-4)


def test_smoke_with_depth_is_a_volume_beer_lambert_from_the_median_depth():
    v, d = 120, 0.4
    flat = np.full((48, 64, 3), v, np.uint8)
    a = _smoke_alpha(v, d)  # the flat haze: the opacity at the median depth
    depth = np.full((48, 64), 0.08, np.float32)
    np.testing.assert_allclose(effects.smoke(flat, d, 5, depth), effects.smoke(flat, d, 5), atol=1e-3)
    # Left third at half the median depth (an instrument in front), right third at twice it.
    depth[:, :21], depth[:, 43:] = 0.04, 0.16
    level = 0.3 + 0.7 * v / 255.0
    out = effects.smoke(flat, d, 5, depth).astype(np.float64)
    got = (out - v) / (effects.SMOKE_RGB * level - v)
    ratio = (depth / np.median(depth))[..., None]
    np.testing.assert_allclose(got, 1 - (1 - a) ** ratio, atol=2e-4)
    assert got[:, :21].mean() < a[:, :21].mean() and got[:, 43:].mean() > a[:, 43:].mean()
    # No surface (depth 0) is hazed as the farthest surface (0.16 m) would be.
    depth[:, :5] = 0.0
    out0 = effects.smoke(flat, d, 5, depth).astype(np.float64)
    got0 = (out0 - v) / (effects.SMOKE_RGB * level - v)
    ratio0 = np.where(depth > 0, depth, 0.16) / np.median(np.where(depth > 0, depth, 0.16))
    np.testing.assert_allclose(got0, 1 - (1 - a) ** ratio0[..., None], atol=2e-4)
    rec = {"smoke_density": d, "smoke_seed": 5}
    np.testing.assert_array_equal(
        effects.apply_effects(flat, K, rec, 0, depth=depth), effects._to_u8(effects.smoke(flat, d, 5, depth))
    )


def test_smoke_is_the_same_in_both_eyes_and_follows_its_seed():
    img = _img()
    rec = {"smoke_density": 0.4, "smoke_seed": 9, "noise_std": 0.0}
    left = effects.apply_effects(img, K, rec, 0)
    np.testing.assert_array_equal(left, effects.apply_effects(img, K, rec, 1))
    assert not np.array_equal(left, effects.apply_effects(img, K, rec | {"smoke_seed": 10}, 0))
    dark = np.full((48, 64, 3), 20, np.uint8)
    assert effects.smoke(dark, 0.5, 0).mean() > 30


# -- JPEG compression ---------------------------------------------------------------------------


def _psnr(a, b):
    mse = ((a.astype(np.float64) - b) ** 2).mean()
    return 10 * math.log10(255**2 / mse)


def test_compression_changes_the_image_within_psnr_bounds_of_its_quality():
    img = _smooth()
    psnr = {}
    for q in (10, 50, 95):
        out = effects.apply_effects(img, K, {"compression_quality": float(q)}, 0)
        assert out.dtype == np.uint8 and out.shape == img.shape
        assert not np.array_equal(out, img)
        psnr[q] = _psnr(out, img)
        # The image stays a valid RGB image: it round-trips through the shard encoder exactly.
        cell = dataset.image_cell(dataset.encode_rgb(out), "x.png")
        np.testing.assert_array_equal(dataset.decode_image(cell), out)
    # JPEG of a smooth image: ~27 dB at q10, ~37 dB at q50, ~46 dB at q95 (a channel swap or a
    # quality read on another scale lands far outside these).
    assert 24 < psnr[10] < 32
    assert 33 < psnr[50] < 42
    assert psnr[95] > 42
    assert psnr[10] < psnr[50] < psnr[95]


# -- RGB only -----------------------------------------------------------------------------------

TINY = """
[render]
width = 64
height = 48
num_samples = 2

[[scene.assets]]
kind = "tissue_bed"
texture_size = 32
"""


def test_effects_change_the_stored_rgb_but_never_depth_or_instances():
    recipe = loads_recipe(TINY)
    sample = draw_sample(recipe, 0)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.03, 0.2, (48, 64)).astype(np.float32)
    depth[:5] = 0
    ids = rng.integers(0, 5, (48, 64)).astype(np.uint16)
    eyes = {eye: EyeRender(_img(k), depth + k * 1e-3, ids + k, K, np.eye(4)) for k, eye in enumerate(("left", "right"))}
    rows = {}
    for name, record in (("off", {}), ("on", ALL_ON)):
        s = copy.copy(sample)
        s.effects = record
        rows[name] = synthetic_row(recipe, s, eyes)
    for eye in ("left", "right"):
        np.testing.assert_array_equal(dataset.decode_image(rows["off"][f"{eye}_image"]), eyes[eye].rgb)
        assert not np.array_equal(dataset.decode_image(rows["on"][f"{eye}_image"]), eyes[eye].rgb)
        for col in (f"{eye}_depth", f"{eye}_instances"):
            assert dataset.cell_bytes(rows["on"][col]) == dataset.cell_bytes(rows["off"][col]), col
        np.testing.assert_array_equal(dataset.decode_u16(rows["on"][f"{eye}_instances"]), eyes[eye].instances)
        got = dataset.decode_depth(rows["on"][f"{eye}_depth"], rows["on"]["depth_scale"])
        np.testing.assert_allclose(got, eyes[eye].depth_m, atol=rows["on"]["depth_scale"])
        assert rows["on"][f"{eye}_K"] == rows["off"][f"{eye}_K"]


# -- bloom --------------------------------------------------------------------------------------


def test_bloom_only_glows_around_highlights():
    img = np.full((48, 64, 3), 80, np.uint8)
    np.testing.assert_array_equal(effects.specular_bloom(img, 1.0), img)
    img[20:24, 30:34] = 255
    out = effects.specular_bloom(img, 1.0)
    assert out[22, 36, 0] > 80 and out[0, 0, 0] == 80
    assert (out >= img - 1e-4).all()  # a glow only adds light


def _meeting_planes(z_right: float, h=96, w=160, z_left=0.1):
    """Two instances side by side: id 1 at depth ``z_left`` left of column 80, id 2 at
    ``z_right`` from it on (equal depths: a seam where they meet; else one occludes the other)."""
    depth = np.full((h, w), z_left, np.float32)
    depth[:, 80:] = z_right
    ids = np.ones((h, w), np.uint16)
    ids[:, 80:] = 2
    return depth, ids


def test_contact_seams_are_where_two_instances_meet_not_where_one_occludes_another():
    depth, ids = _meeting_planes(0.1)
    seam = effects.contact_seams(depth, ids, 0.002)
    assert seam[:, 79:81].all() and seam.sum() == 2 * depth.shape[0]
    # A 5 cm step is an occlusion boundary; a background pixel (id 0) meets nothing.
    assert not effects.contact_seams(*_meeting_planes(0.15), 0.002).any()
    ids[:, 80:] = 0
    assert not effects.contact_seams(depth, ids, 0.002).any()


@pytest.mark.parametrize("strength, radius", [(0.5, 0.002), (0.3, 0.001)])
def test_contact_shadow_darkens_a_gaussian_crease_of_the_radius_seen_at_the_seam(strength, radius):
    depth, ids = _meeting_planes(0.1)
    K1 = stereo_rig.make_K(400.0, 400.0, 79.5, 47.5)
    rgb = np.full((*depth.shape, 3), 200, np.uint8)
    out = effects.contact_shadow(rgb, K1, depth, ids, strength, radius)
    assert out.shape == rgb.shape and not np.shares_memory(out, rgb)
    lin = (out[48] / 200.0) ** 2.2  # the linear factor along a row
    # The seam samples are the coarse columns either side of column 80 (76 and 80 with step 4):
    # at x the darkening is strength * exp(-(d / w)^2), d the distance to the nearer one, w the
    # radius seen at 10 cm (fx r / z), interpolated linearly between the coarse samples.
    s, w = effects.CONTACT_STEP, 400.0 * radius / 0.1
    coarse = np.arange(0, depth.shape[1], s)
    d = np.minimum(np.abs(coarse - 76), np.abs(coarse - 80))
    occ = np.interp(np.arange(depth.shape[1]), coarse, strength * np.exp(-((d / w) ** 2)))
    for c, k in enumerate(effects.CONTACT_RGB):
        np.testing.assert_allclose(lin[:, c], 1 - k * occ, atol=0.01)
    assert lin[78, 1] == pytest.approx(1 - strength, abs=0.01)  # full strength at the seam
    assert lin[0, 1] > 0.995  # far from it, untouched


def test_contact_shadow_spares_what_lies_behind_and_is_identity_without_a_seam():
    K1 = stereo_rig.make_K(400.0, 400.0, 79.5, 47.5)
    rgb = np.full((96, 160, 3), 200, np.uint8)
    # An occlusion boundary, no contact: nothing changes (the input itself comes back).
    depth, ids = _meeting_planes(0.15)
    assert effects.contact_shadow(rgb, K1, depth, ids, 0.5, 0.002) is rgb
    assert effects.contact_shadow(rgb, K1, *_meeting_planes(0.1), 0.0, 0.002) is rgb
    # Seam between ids 1 and 2 at 10 cm; a third surface 3 cm behind, right beside it in the
    # image (rows 0-39, columns 84 on): it shares the crease's pixels, not its depth.
    depth, ids = _meeting_planes(0.1)
    depth[:40, 84:] = 0.13
    ids[:40, 84:] = 3
    out = effects.contact_shadow(rgb, K1, depth, ids, 0.5, 0.002)
    assert (out[:36, 88:] == 200).all()
    assert (out[60:, 80:84, 1] < 200 * 0.6 ** (1 / 2.2) + 1).all()  # the crease itself


def test_apply_effects_shades_contacts_only_given_depth_and_ids():
    depth, ids = _meeting_planes(0.1)
    rgb = np.full((*depth.shape, 3), 200, np.uint8)
    params = {"contact_shadow": 0.5, "contact_radius_m": 0.002}
    K1 = stereo_rig.make_K(400.0, 400.0, 79.5, 47.5)
    np.testing.assert_array_equal(effects.apply_effects(rgb, K1, params, 0, depth=depth), rgb)
    out = effects.apply_effects(rgb, K1, params, 0, depth=depth, ids=ids)
    assert out.dtype == np.uint8 and out[48, 80, 1] < 170 and out[48, 0, 1] == 200
