"""Sim-to-real augmentation: identity at zero strength, ranges kept, analytic effects, options."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surgical3d.errors import OptionError
from surgical3d.train.augment import AugmentOptions, augment_pair, blur, draw
from surgical3d.train.config import FinetuneConfig


def _pair(B=3, H=24, W=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, 3, H, W, generator=g) * 2 - 1, torch.rand(B, 3, H, W, generator=g) * 2 - 1


def test_zero_strength_is_the_identity_and_returns_the_inputs():
    a, b = _pair()
    x, y = augment_pair(a, b, AugmentOptions(), np.random.default_rng(0))
    assert x is a and y is b
    assert not AugmentOptions().enabled


@pytest.mark.parametrize(
    "opts",
    [
        AugmentOptions(exposure_ev=1.5),
        AugmentOptions(colour=0.8),
        AugmentOptions(blur_px=2.0),
        AugmentOptions(noise=0.1),
        AugmentOptions(jpeg_quality=20),
        AugmentOptions(specular=3.0),
        AugmentOptions(relight=1.0),
        AugmentOptions(exposure_ev=1, colour=0.5, blur_px=1, noise=0.05, jpeg_quality=30, specular=2, relight=1),
    ],
)
def test_every_degradation_keeps_shape_dtype_range_and_leaves_inputs_alone(opts):
    a, b = _pair()
    a0, b0 = a.clone(), b.clone()
    x, y = augment_pair(a, b, opts, np.random.default_rng(1))
    for out, inp in ((x, a), (y, b)):
        assert out.shape == inp.shape and out.dtype == inp.dtype
        assert float(out.min()) >= -1.0 and float(out.max()) <= 1.0
        assert not torch.equal(out, inp)
    assert torch.equal(a, a0) and torch.equal(b, b0)
    # Same generator state, same draws (resumed runs see the same images).
    x2, y2 = augment_pair(a, b, opts, np.random.default_rng(1))
    assert torch.equal(x, x2) and torch.equal(y, y2)


def test_exposure_is_a_clipped_gain_of_two_to_the_ev_shared_by_both_eyes():
    a, b = _pair()
    opts = AugmentOptions(exposure_ev=1.0)
    ev = draw(opts, a.shape[0], np.random.default_rng(5))["ev"]
    x, y = augment_pair(a, b, opts, np.random.default_rng(5))
    for out, inp in ((x, a), (y, b)):
        gain = torch.from_numpy(2.0**ev).float().view(-1, 1, 1, 1)
        expect = ((inp + 1) / 2 * gain).clamp(0, 1) * 2 - 1
        torch.testing.assert_close(out, expect, atol=1e-6, rtol=0)


def test_relighting_is_one_smooth_gain_field_per_pair_within_its_stops_for_both_eyes():
    # Mid-grey images, so nothing clips at +-1 stop: the gain is the output over the input.
    B, H, W = 4, 48, 64
    a = torch.full((B, 3, H, W), -0.5)  # 0.25 in [0, 1]
    opts = AugmentOptions(relight=1.0)
    p = draw(opts, B, np.random.default_rng(7))
    x, y = augment_pair(a, a.clone(), opts, np.random.default_rng(7))
    gain = ((x + 1) / 2 / 0.25).numpy()
    torch.testing.assert_close(x, y)  # one light for both eyes
    for i in range(B):
        g = gain[i, 0]
        np.testing.assert_allclose(gain[i], np.broadcast_to(g, (3, H, W)), atol=1e-6)  # a grey gain
        log2 = np.log2(g)
        # Within +-amp stops, reaching it somewhere (the field is scaled to max |F| = 1).
        assert np.abs(log2).max() == pytest.approx(p["relight_amp"][i], abs=2e-3)
        # Smooth: neighbouring pixels differ by at most what the fastest wave allows, 2 pi f amp
        # stops per frame width (sum of three waves over their peak: at most three times that).
        step = np.abs(np.diff(log2, axis=1)).max()
        assert step <= 3 * 2 * np.pi * 1.2 * p["relight_amp"][i] / W + 1e-6
    assert np.ptp(p["relight_amp"]) > 0.1  # drawn per pair
    # Off, nothing is drawn for it: the other augmentations' draws stay those of older runs.
    base = AugmentOptions(exposure_ev=1.0)
    assert (
        draw(base, B, np.random.default_rng(3))["ev"].tolist()
        == draw(AugmentOptions(exposure_ev=1.0, relight=0.5), B, np.random.default_rng(3))["ev"].tolist()
    )
    assert "relight_amp" not in draw(base, B, np.random.default_rng(3))


def test_contrast_and_saturation_keep_the_mean_grey_and_the_gains_scale_each_channel():
    # A grey image: saturation and contrast around its own mean grey cannot move its mean.
    grey = torch.full((1, 3, 32, 32), 0.2)
    grey[..., :16] = -0.4
    x, _ = augment_pair(grey, grey.clone(), AugmentOptions(colour=0.5), np.random.default_rng(2))
    p = draw(AugmentOptions(colour=0.5), 1, np.random.default_rng(2))
    # Mean of each channel = mean grey times that channel's white-balance gain (no clipping here).
    mean01 = float(((grey + 1) / 2).mean())
    got = ((x + 1) / 2).mean(dim=(0, 2, 3))
    torch.testing.assert_close(got, torch.tensor(mean01 * p["gains"][0], dtype=torch.float32), atol=1e-5, rtol=0)


def test_blur_keeps_a_constant_image_and_spreads_a_point_like_a_gaussian():
    flat = torch.full((1, 3, 20, 20), 0.3)
    torch.testing.assert_close(blur(flat, 1.5), flat)
    dot = torch.zeros(1, 3, 41, 41)
    dot[..., 20, 20] = 1.0
    out = blur(dot, 2.0)
    assert abs(float(out[0, 0].sum()) - 1.0) < 1e-5
    # The second moment of the blurred point is sigma^2 along each axis.
    ys = torch.arange(41, dtype=torch.float32) - 20
    var_x = float((out[0, 0].sum(0) * ys**2).sum())
    assert abs(var_x - 4.0) < 0.05
    assert torch.equal(blur(dot, 0.0), dot)


def test_noise_has_zero_mean_and_the_read_plus_shot_sigma():
    mid = torch.zeros(1, 3, 200, 200)  # 0.5 in [0, 1]: far from both clipping ends
    opts = AugmentOptions(noise=0.04)
    sigma = draw(opts, 1, np.random.default_rng(3))["noise"][0]
    x, _ = augment_pair(mid, mid.clone(), opts, np.random.default_rng(3))
    d = (x + 1) / 2 - 0.5
    assert abs(float(d.mean())) < 3 * sigma * np.sqrt(1.5) / np.sqrt(d.numel()) + 1e-4
    assert abs(float(d.std()) / (sigma * np.sqrt(1.5)) - 1) < 0.02


def test_jpeg_is_the_opencv_round_trip_at_the_drawn_quality():
    import cv2

    a, b = _pair(B=2, H=32, W=48)
    opts = AugmentOptions(jpeg_quality=10)
    q = draw(opts, 2, np.random.default_rng(4))["jpeg"]
    assert all(10 <= v <= 95 for v in q)
    x, _ = augment_pair(a, b, opts, np.random.default_rng(4))
    for i in range(2):
        rgb = np.clip(np.rint(((a[i] + 1) / 2).permute(1, 2, 0).numpy() * 255), 0, 255).astype(np.uint8)
        _, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(q[i])])
        dec = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255
        np.testing.assert_allclose(((x[i] + 1) / 2).permute(1, 2, 0).numpy(), dec, atol=1e-6)


def test_highlights_only_brighten_and_saturate_their_centre():
    dark = torch.full((1, 3, 64, 64), -0.8)
    x, y = augment_pair(dark, dark.clone(), AugmentOptions(specular=4.0), np.random.default_rng(6))
    counts = draw(AugmentOptions(specular=4.0), 1, np.random.default_rng(6))["highlights"]
    for out, n in ((x, counts[0, 0]), (y, counts[1, 0])):
        assert bool((out >= dark - 1e-7).all())
        assert (float(out.max()) == 1.0) == (n > 0)


def test_options_are_validated_and_map_from_the_finetune_fields():
    cfg = FinetuneConfig(data=["x"], out="y", aug_noise=0.02, aug_jpeg_quality=40, aug_specular=1.0)
    assert cfg.augment_options() == AugmentOptions(noise=0.02, jpeg_quality=40, specular=1.0)
    bad = [
        ({"aug_jpeg_quality": 99}, "--aug-jpeg-quality = 99: must be 0 (off) or 1 to 95"),
        ({"aug_blur_px": -1.0}, "--aug-blur-px = -1.0: must be a finite number >= 0"),
        ({"aug_colour": 1.5}, "--aug-colour = 1.5: must be at most 1 (factors stay >= 0)"),
        ({"crop": "middle"}, "--crop = 'middle': must be 'center' or 'random'"),
        ({"norm_mode": "avg"}, "--norm-mode = 'avg': must be [?]avg_dis or [?]avg_log1p"),
        ({"depth_weight": -0.5}, "--depth-weight = -0.5: must be a finite number >= 0"),
        ({"threads": -1}, "--threads = -1: must be >= 0 (0: torch's default)"),
    ]
    for fields, message in bad:
        with pytest.raises(OptionError) as err:
            FinetuneConfig(data=["x"], out="y", **fields).validate()
        assert str(err.value) == message
