"""Stereograms (``stereogram_steps`` / ``stereogram_prob``): view 2 is view 1's texture seen
through the pair's exact geometry. Checked against the analytic shift of a fronto-parallel plane
seen by a rectified rig, against a tilted plane's closed-form disparity, and on real loader rows
(the plane fixtures), where the projection of view 2's points must be where stereo puts them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from plane_rows import write_plane_dataset

from surgical3d.data import StereoPairs
from surgical3d.errors import OptionError
from surgical3d.train.config import FinetuneConfig
from surgical3d.train.stereogram import random_texture, stereogram_images
from surgical3d.train.trainer import _stereograms, finetune

W, H = 48, 32
#: The loader keys a stereogram reads.
KEYS = ("img", "pts3d", "valid_mask", "camera_intrinsics")
K = np.array([[40.0, 0.0, 23.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])


def _rig_views(depth2: np.ndarray, baseline: float) -> tuple[dict, dict]:
    """A rectified pair (view 2 at +baseline along x); view 2 sees z-depth ``depth2`` (H, W)."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    x2 = (u - K[0, 2]) / K[0, 0] * depth2
    y2 = (v - K[1, 2]) / K[1, 1] * depth2
    pts2 = np.stack([x2 + baseline, y2, depth2], -1)  # in view 1's frame
    valid = depth2 > 0
    v1 = {
        "img": torch.zeros(1, 3, H, W),
        "camera_intrinsics": torch.from_numpy(K[None]).float(),
    }
    v2 = {
        "img": torch.zeros(1, 3, H, W),
        "pts3d": torch.from_numpy(pts2[None]).float(),
        "valid_mask": torch.from_numpy(valid[None]),
    }
    return v1, v2


def test_a_fronto_parallel_plane_shifts_the_texture_by_the_disparity():
    """Plane at z = 0.1 m, baseline 5 mm, f = 40 px: disparity f·B/z = 2 px exactly, so view 2's
    pixel (u, v) shows view 1's (u + 2, v); the last two columns map outside view 1."""
    v1, v2 = _rig_views(np.full((H, W), 0.1), 0.005)
    img1, img2 = stereogram_images(v1, v2, np.random.default_rng(0))
    np.testing.assert_allclose(img2[0, :, :, : W - 2].numpy(), img1[0, :, :, 2:].numpy(), atol=1e-5)
    # Outside view 1: an independent texture, not the border column of view 1 repeated.
    assert not torch.allclose(img2[0, :, :, W - 2 :], img1[0, :, :, W - 1 :].expand(3, H, 2), atol=1e-3)


def test_a_tilted_plane_follows_the_closed_form_disparity():
    """Depth varying across columns: view 2's pixel u shows view 1 at u + f·B/z(u), sampled
    bilinearly (checked against numpy's own interpolation of view 1's rows)."""
    z = np.linspace(0.05, 0.2, W)[None].repeat(H, 0)
    v1, v2 = _rig_views(z, 0.004)
    img1, img2 = stereogram_images(v1, v2, np.random.default_rng(1))
    u_src = np.arange(W) + K[0, 0] * 0.004 / z[0]
    inside = u_src <= W - 1
    for c in range(3):
        for row in (0, 13, H - 1):
            expected = np.interp(u_src[inside], np.arange(W), img1[0, c, row].numpy())
            np.testing.assert_allclose(img2[0, c, row, inside].numpy(), expected, atol=1e-5)


def test_pixels_without_geometry_get_a_texture_of_their_own_and_inputs_are_untouched():
    z = np.full((H, W), 0.1)
    z[:, :10] = 0.0
    v1, v2 = _rig_views(z, 0.0)  # zero baseline: where there is geometry, view 2 equals view 1
    before = v1["img"].clone(), v2["img"].clone()
    img1, img2 = stereogram_images(v1, v2, np.random.default_rng(2))
    np.testing.assert_allclose(img2[0, :, :, 10:].numpy(), img1[0, :, :, 10:].numpy(), atol=1e-5)
    assert float((img2[0, :, :, :10] - img1[0, :, :, :10]).abs().mean()) > 0.05
    assert torch.equal(v1["img"], before[0]) and torch.equal(v2["img"], before[1])


def test_the_texture_is_seeded_in_range_and_varies():
    a = random_texture(2, H, W, np.random.default_rng(5))
    b = random_texture(2, H, W, np.random.default_rng(5))
    c = random_texture(2, H, W, np.random.default_rng(6))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == (2, 3, H, W) and float(a.min()) >= -1 and float(a.max()) <= 1
    assert float(a.std()) > 0.2  # a texture, not a flat image
    assert not torch.allclose(a[0], a[1])


@pytest.fixture(scope="module")
def planes(tmp_path_factory):
    root = tmp_path_factory.mktemp("planes")
    write_plane_dataset(root, [4])
    write_plane_dataset(root, [2], split="val")
    return root


def test_on_loader_rows_view_2_shows_view_1_where_stereo_puts_it(planes):
    """The plane fixtures (a converged, non-rectified rig): warping view 1's stereogram by view 2's
    point map reproduces view 2 on every pixel whose point lies inside view 1."""
    ds = StereoPairs(planes, split="train", resolution=(64, 48))
    items = [ds[i] for i in range(2)]
    v1, v2 = (
        {k: torch.stack([torch.as_tensor(it[j][k]) for it in items]) for k in items[0][j] if k in KEYS} for j in (0, 1)
    )
    img1, img2 = stereogram_images(v1, v2, np.random.default_rng(3))
    Kb = v1["camera_intrinsics"].double().numpy()
    pts = v2["pts3d"].double().numpy()
    for b in range(2):
        x = pts[b] @ Kb[b].T
        u, v = x[..., 0] / x[..., 2], x[..., 1] / x[..., 2]
        ok = v2["valid_mask"][b].numpy() & (u >= 0) & (u <= 63) & (v >= 0) & (v <= 47)
        assert ok.mean() > 0.5
        # Independent bilinear interpolation of view 1 at (u, v).
        u0, v0 = np.floor(u[ok]).astype(int), np.floor(v[ok]).astype(int)
        u1, v1_ = np.minimum(u0 + 1, 63), np.minimum(v0 + 1, 47)
        a, c = u[ok] - u0, v[ok] - v0
        t = img1[b].double().numpy()
        expected = (
            t[:, v0, u0] * (1 - a) * (1 - c)
            + t[:, v0, u1] * a * (1 - c)
            + t[:, v1_, u0] * (1 - a) * c
            + t[:, v1_, u1] * a * c
        )
        np.testing.assert_allclose(img2[b].double().numpy()[:, ok], expected, atol=1e-4)


def test_the_schedule_repaints_all_pairs_first_then_each_with_its_probability():
    B = 64
    z = np.full((H, W), 0.1)
    base1, base2 = _rig_views(z, 0.003)
    v1 = {k: t.expand(B, *t.shape[1:]).clone() for k, t in base1.items()}
    v2 = {k: t.expand(B, *t.shape[1:]).clone() for k, t in base2.items()}
    cfg = FinetuneConfig(data=["x"], out="-", stereogram_steps=3, stereogram_prob=0.25)
    a1, a2 = dict(v1), dict(v2)
    _stereograms(a1, a2, cfg, step=2, micro=0)
    assert all(float(a1["img"][i].abs().sum()) > 0 for i in range(B))
    b1, b2 = dict(v1), dict(v2)
    _stereograms(b1, b2, cfg, step=3, micro=0)
    painted = np.array([float(b1["img"][i].abs().sum()) > 0 for i in range(B)])
    assert 0 < painted.sum() < B  # about a quarter of them
    untouched = ~painted
    assert torch.equal(b1["img"][untouched], v1["img"][untouched])
    assert torch.equal(b2["img"][untouched], v2["img"][untouched])
    c1, c2 = dict(v1), dict(v2)
    _stereograms(c1, c2, cfg, step=3, micro=0)
    assert torch.equal(c1["img"], b1["img"])  # seeded by (seed, step, micro-batch): a resume repaints the same


@pytest.mark.parametrize(
    ("key", "value", "flag"),
    [
        ("stereogram_steps", -1, "--stereogram-steps"),
        ("stereogram_steps", 1.5, "--stereogram-steps"),
        ("stereogram_prob", 1.5, "--stereogram-prob"),
    ],
)
def test_bad_values_are_refused(key, value, flag):
    with pytest.raises(OptionError) as err:
        FinetuneConfig(data=["x"], out="-", **{key: value}).validate()
    assert flag in str(err.value)


def test_a_run_with_a_stereogram_curriculum_trains_and_resumes_the_same(planes, tmp_path):
    kw = dict(
        data=[str(planes)],
        steps=6,
        batch_size=2,
        resolution=(64, 48),
        eval_every=100,
        checkpoint_every=100,
        stereogram_steps=3,
        stereogram_prob=0.5,
        lr=1e-4,
        warmup_steps=1,
    )
    full = finetune(FinetuneConfig(out=str(tmp_path / "a"), **kw), show_progress=False)["train_losses"]
    first = finetune(FinetuneConfig(out=str(tmp_path / "b"), **kw), show_progress=False, stop_at=2)["train_losses"]
    rest = finetune(FinetuneConfig(out=str(tmp_path / "b"), **kw), show_progress=False)["train_losses"]
    assert len(full) == 6 and all(np.isfinite(full))
    assert first + rest == full
