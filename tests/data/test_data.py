"""surgical3d.data: view dicts, exact geometry through crop / resize, streaming splits and resume,
mixing, bad shards. Data: analytic plane shards written by the test and a tiny rendered dataset."""

from __future__ import annotations

import json
import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from helpers import ROOT
from plane_rows import (
    DEPTH_SCALE,
    PLANE_NORMAL,
    H,
    W,
    plane_offset,
    plane_row,
    write_plane_dataset,
)
from torch.utils.data import DataLoader

from surgical3d import dataset
from surgical3d.data import StereoPairs, StreamingStereoPairs, plan_crop, shuffle_buffer_order
from surgical3d.errors import DatasetError, ShardError

# --------------------------------------------------------------------------------------------
# Data


@pytest.fixture(scope="session")
def planes(tmp_path_factory) -> Path:
    """15 plane pairs in 3 train shards of 5 rows, row groups of 2 (so 2, 2, 1 per shard)."""
    root = tmp_path_factory.mktemp("planes")
    write_plane_dataset(root, [5, 5, 5])
    return root


@pytest.fixture(scope="session")
def pseudo(tmp_path_factory) -> Path:
    """6 pseudo-labelled pairs: confidence-filtered left depth, no right depth."""
    root = tmp_path_factory.mktemp("pseudo")
    write_plane_dataset(root, [6], source="pseudo", prefix="video", drop_right_depth=True)
    return root


@pytest.fixture(scope="session")
def rendered(tmp_path_factory) -> Path:
    """The quickstart recipe rendered at 64x48, 8 samples (real renders, real manifest)."""
    from surgical3d.recipe import loads_recipe
    from surgical3d.synth import render_dataset

    qs = ROOT / "recipes" / "quickstart.toml"
    # The values go into the recipe text itself: render_dataset's workers re-read recipe.text.
    text = qs.read_text()
    for key, value in {"width": 64, "height": 48, "num_samples": 8, "samples_per_shard": 4}.items():
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, count=1, flags=re.M)
        assert n == 1, key
    recipe = loads_recipe(text, path=qs)
    out = tmp_path_factory.mktemp("rendered") / "quick"
    render_dataset(recipe, out)
    assert json.loads((out / "surgical3d.json").read_text())["width"] == 64
    return out


def _stored(root: Path) -> dict[str, dict]:
    """sample_id → stored row (pyarrow only), for independent checks."""
    rows = {}
    for p in sorted((root / "data").glob("*.parquet")):
        for r in pq.read_table(p).to_pylist():
            rows[r["sample_id"]] = r
    return rows


def _independent_pts3d(depth: np.ndarray, K: np.ndarray, c2w_first: np.ndarray, c2w_view: np.ndarray) -> np.ndarray:
    """X_first = inv(c2w_first) · c2w_view · (depth · K⁻¹ [u, v, 1]), pixel by pixel in float64."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u, v, np.ones_like(u)], -1)
    cam = depth[..., None].astype(np.float64) * np.einsum("ij,hwj->hwi", np.linalg.inv(K.astype(np.float64)), pix)
    T = np.linalg.inv(c2w_first) @ c2w_view
    return np.einsum("ij,hwj->hwi", T[:3, :3], cam) + T[:3, 3]


def _check_geometry(view: dict, first_c2w: np.ndarray, view_c2w: np.ndarray) -> None:
    valid = view["valid_mask"]
    assert valid.any()
    expected = _independent_pts3d(view["depthmap"], view["camera_intrinsics"], first_c2w, view_c2w)
    # float32 K and points differ from the float64 formula by ~1e-9 m.
    np.testing.assert_allclose(view["pts3d"][valid], expected[valid], rtol=2e-6, atol=1e-8)
    np.testing.assert_array_equal(view["pts3d"][~valid], 0.0)
    np.testing.assert_allclose(view["camera_pose"], np.linalg.inv(first_c2w) @ view_c2w, atol=2e-7)
    # Projecting pts3d with the cropped intrinsics lands on the pixel grid.
    T = np.linalg.inv(view["camera_pose"].astype(np.float64))
    X = view["pts3d"].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    K = view["camera_intrinsics"].astype(np.float64)
    u = K[0, 0] * X[..., 0] / np.where(valid, X[..., 2], 1) + K[0, 2]
    v = K[1, 1] * X[..., 1] / np.where(valid, X[..., 2], 1) + K[1, 2]
    gu, gv = np.meshgrid(np.arange(valid.shape[1]), np.arange(valid.shape[0]))
    assert np.abs(u - gu)[valid].max() <= 1e-3 and np.abs(v - gv)[valid].max() <= 1e-3


def _check_pair_geometry(v1: dict, v2: dict, stored: dict) -> dict:
    """:func:`_check_geometry` of both views of a pair against its stored row; returns the row."""
    row = stored[v1["instance"].split("/")[0]]
    c2w = {e: np.array(row[f"{e}_cam2world"]).reshape(4, 4) for e in ("left", "right")}
    _check_geometry(v1, c2w["left"], c2w["left"])
    _check_geometry(v2, c2w["left"], c2w["right"])
    return row


# --------------------------------------------------------------------------------------------
# View dicts and geometry


def test_view_dicts_have_dust3r_keys_shapes_and_ranges(planes):
    ds = StereoPairs(planes, resolution=(32, 24))
    assert len(ds) == 15
    v1, v2 = ds[3]
    for v, eye in ((v1, "left"), (v2, "right")):
        assert v["img"].shape == (3, 24, 32) and v["img"].dtype == torch.float32
        assert -1.0 <= float(v["img"].min()) and float(v["img"].max()) <= 1.0
        assert v["true_shape"].tolist() == [24, 32] and v["true_shape"].dtype == np.int32
        assert v["depthmap"].shape == (24, 32) and v["depthmap"].dtype == np.float32
        assert v["pts3d"].shape == (24, 32, 3) and v["pts3d"].dtype == np.float32
        assert v["valid_mask"].dtype == bool and v["valid_mask"].all()
        assert v["camera_intrinsics"].shape == (3, 3) and v["camera_pose"].shape == (4, 4)
        assert v["instance"] == f"plane-00000003/{eye}" and v["label"] == "plane-scene-1"
        assert v["dataset"] == planes.name and v["is_metric_scale"] is True and v["eye"] == eye
    assert v1["idx"] == (3, 0, 0) and v2["idx"] == (3, 0, 1)
    np.testing.assert_array_equal(v1["camera_pose"], np.eye(4))


def test_img_is_the_stored_rgb_normalised(planes):
    v1, _ = StereoPairs(planes, resolution=None)[0]
    rgb = dataset.decode_image(_stored(planes)["plane-00000000"]["left_image"])
    np.testing.assert_allclose(((v1["img"].numpy() + 1) * 127.5).transpose(1, 2, 0), rgb, atol=1e-4)


@pytest.mark.parametrize("resolution", [None, (32, 24), (48, 20), (96, 72), (512, 384), (512, 160)])
def test_pts3d_equals_independent_computation_and_lies_on_the_plane(planes, resolution):
    stored = _stored(planes)
    ds = StereoPairs(planes, resolution=resolution, crop="random", seed=3)
    for i in (0, 7, 14):
        v1, v2 = ds[i]
        row = _check_pair_geometry(v1, v2, stored)
        # Analytic truth: both views' points lie on the row's plane (left frame) up to the 10 µm
        # depth quantisation, after any crop / resize.
        d = plane_offset(int(row["frame_index"]))
        for v in (v1, v2):
            assert np.abs(v["pts3d"][v["valid_mask"]] @ PLANE_NORMAL - d).max() < 1.5 * DEPTH_SCALE


def test_crop_resize_keeps_K_exact_under_the_pixel_centre_convention():
    K = np.array([[50.0, 0.0, 31.3], [0.0, 52.0, 23.7], [0, 0, 1]])
    for (w, h), out in [
        ((64, 48), (32, 24)),
        ((1920, 1080), (512, 384)),
        ((1280, 720), (512, 288)),
        ((64, 48), (512, 384)),
    ]:
        cr = plan_crop(w, h, *out, mode="random", rng=np.random.default_rng(0))
        assert 0 <= cr.x0 <= w - cr.w and 0 <= cr.y0 <= h - cr.h
        K2 = cr.apply_K(K)
        u2, v2 = np.meshgrid(np.arange(out[0], dtype=float), np.arange(out[1], dtype=float))
        # Pixel (u', v') of the output sees the source point (u' + 0.5) / s - 0.5 + x0: same ray.
        us, vs = (u2 + 0.5) * cr.w / out[0] - 0.5 + cr.x0, (v2 + 0.5) * cr.h / out[1] - 0.5 + cr.y0
        np.testing.assert_allclose((u2 - K2[0, 2]) / K2[0, 0], (us - K[0, 2]) / K[0, 0], atol=1e-12)
        np.testing.assert_allclose((v2 - K2[1, 2]) / K2[1, 1], (vs - K[1, 2]) / K[1, 1], atol=1e-12)


def test_crop_zoom_shrinks_the_window_and_keeps_K_exact():
    K = np.array([[328.8, 0.0, 239.5], [0.0, 328.8, 134.5], [0, 0, 1]])
    fit = plan_crop(480, 270, 192, 144)
    assert (fit.w, fit.h) == (360, 270)
    # 1.875 times the fitted 0.533 scale is the source's own pixels: a 192 x 144 window, unscaled.
    native = plan_crop(480, 270, 192, 144, zoom=1.875)
    assert (native.w, native.h, native.x0, native.y0) == (192, 144, 144, 63)
    np.testing.assert_allclose(native.apply_K(K), [[328.8, 0, 239.5 - 144], [0, 328.8, 134.5 - 63], [0, 0, 1]])
    for zoom in (1.0, 1.3, 2.0, 4.5):
        cr = plan_crop(480, 270, 192, 144, mode="random", rng=np.random.default_rng(1), zoom=zoom)
        assert 0 <= cr.x0 <= 480 - cr.w and 0 <= cr.y0 <= 270 - cr.h
        assert abs(cr.h - 270 / zoom) <= 0.5 and abs(cr.w - 360 / zoom) <= 0.5
        K2 = cr.apply_K(K)
        u2, v2 = np.meshgrid(np.arange(192, dtype=float), np.arange(144, dtype=float))
        us, vs = cr.source_pixel(u2, v2)
        np.testing.assert_allclose((u2 - K2[0, 2]) / K2[0, 0], (us - K[0, 2]) / K[0, 0], atol=1e-12)
        np.testing.assert_allclose((v2 - K2[1, 2]) / K2[1, 1], (vs - K[1, 2]) / K[1, 1], atol=1e-12)
    for bad in (0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="zoom"):
            plan_crop(480, 270, 192, 144, zoom=bad)


def test_crop_zoom_draws_per_pair_within_its_range_and_keeps_the_geometry(planes):
    stored = _stored(planes)
    ds = StereoPairs(planes, resolution=(32, 24), crop="random", crop_zoom=(1.0, 2.0), seed=5)
    fx = []
    for i in range(len(ds)):
        v1, v2 = ds[i]
        row = _check_pair_geometry(v1, v2, stored)
        fx.append(v1["camera_intrinsics"][0, 0] / np.array(row["left_K"]).reshape(3, 3)[0, 0])
    fit = 32 / plan_crop(W, H, 32, 24).w
    zooms = np.array(fx) / fit
    assert zooms.min() >= 1.0 - 0.05 and zooms.max() <= 2.0 + 0.1 and zooms.max() - zooms.min() > 0.3
    # A range of one value draws nothing: the pairs equal those of the same seed without zoom.
    a = StereoPairs(planes, resolution=(32, 24), crop="random", seed=5)[4][0]
    b = StereoPairs(planes, resolution=(32, 24), crop="random", crop_zoom=(1.0, 1.0), seed=5)[4][0]
    np.testing.assert_array_equal(a["img"].numpy(), b["img"].numpy())
    for bad in ((0.9, 2.0), (2.0, 1.5), (1.0, float("inf")), (1.0,)):
        with pytest.raises(ValueError, match=r"crop_zoom = .*need \(lo, hi\) with 1 <= lo <= hi"):
            StereoPairs(planes, resolution=(32, 24), crop_zoom=bad)


def test_resized_pixels_follow_the_same_mapping(tmp_path):
    """A ramp image I = 2u + v resized: each output pixel holds the ramp at its source position."""
    from surgical3d.data.geometry import resize_depth, resize_image

    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    ramp = np.repeat((2 * u + v)[..., None], 3, -1).astype(np.uint8)
    inv_plane = 10.0 + 0.05 * u + 0.08 * v  # 1/z affine in pixels: a plane
    for out in ((32, 24), (40, 20), (128, 96)):
        cr = plan_crop(W, H, *out)
        us, vs = cr.source_pixel(*np.meshgrid(np.arange(out[0], dtype=float), np.arange(out[1], dtype=float)))
        inner = (us >= 1) & (us <= W - 2) & (vs >= 1) & (vs <= H - 2)
        img = resize_image(ramp, cr)[..., 0].astype(float)
        assert np.abs(img - (2 * us + vs))[inner].max() <= 1.0
        z = resize_depth((1.0 / inv_plane).astype(np.float32), cr)
        inside = (us >= 0) & (us <= W - 1) & (vs >= 0) & (vs <= H - 1)
        np.testing.assert_allclose(z[inside], 1.0 / (10.0 + 0.05 * us + 0.08 * vs)[inside], rtol=1e-5)


def test_depth_edges_take_the_nearest_sample_not_a_blend():
    from surgical3d.data.geometry import resize_depth

    depth = np.full((H, W), 0.05, np.float32)
    depth[:, W // 2 :] = 0.10
    depth[:4, :4] = 0.0
    z = resize_depth(depth, plan_crop(W, H, 40, 30))
    assert set(np.unique(z).tolist()) <= {0.0, np.float32(0.05), np.float32(0.10)}


def test_rendered_pairs_are_consistent_between_views(rendered):
    """Real renders: every view's pts3d matches the independent formula, and the right view's
    depth agrees with the left one where both see the same surface."""
    from surgical3d.stereo_rig import stereo_consistency

    stored = _stored(rendered)
    ds = StereoPairs(rendered, split="train", resolution=(48, 32), with_instances=True)
    total = 0
    for i in range(len(ds)):
        v1, v2 = ds[i]
        _check_pair_geometry(v1, v2, stored)
        check = stereo_consistency(
            v1["depthmap"],
            v1["camera_intrinsics"].astype(float),
            np.eye(4),
            v2["depthmap"],
            v2["camera_intrinsics"].astype(float),
            v2["camera_pose"].astype(float),
            v1["instance_mask"],
            v2["instance_mask"],
            tol_rel=2e-3,
        )
        # Grazing views at this size leave few co-visible pixels off depth edges in some samples.
        assert check.covisible > 20 and check.agree_fraction > 0.95, (i, check.covisible, check.agree_fraction)
        total += check.covisible
    assert total > 100 * len(ds)


def test_swap_makes_the_right_camera_view1_and_moves_pts3d_into_its_frame(planes):
    stored = _stored(planes)
    ds = StereoPairs(planes, resolution=(32, 24), swap_prob=1.0)
    v1, v2 = ds[2]
    assert (v1["eye"], v2["eye"]) == ("right", "left")
    row = stored["plane-00000002"]
    c2w = {e: np.array(row[f"{e}_cam2world"]).reshape(4, 4) for e in ("left", "right")}
    _check_geometry(v1, c2w["right"], c2w["right"])
    _check_geometry(v2, c2w["right"], c2w["left"])


def test_color_jitter_changes_rgb_only(planes):
    plain = StereoPairs(planes, resolution=(32, 24))[1]
    jit = StereoPairs(planes, resolution=(32, 24), color_jitter=(0.5, 0.5, 0.5, 0.1))[1]
    for a, b in zip(plain, jit):
        assert not torch.equal(a["img"], b["img"]) and -1 <= float(b["img"].min()) <= float(b["img"].max()) <= 1
        for key in ("depthmap", "pts3d", "valid_mask", "camera_intrinsics"):
            np.testing.assert_array_equal(a[key], b[key])
    # Seeded: the same dataset config gives the same jitter.
    again = StereoPairs(planes, resolution=(32, 24), color_jitter=(0.5, 0.5, 0.5, 0.1))[1]
    assert torch.equal(jit[0]["img"], again[0]["img"])


def test_pseudo_rows_validity_comes_from_the_confidence_filter(pseudo):
    stored = _stored(pseudo)
    ds = StereoPairs(pseudo, resolution=None, with_confidence=True, with_instances=True, swap_prob=1.0)
    v1, v2 = ds[0]
    row = stored["video-00000000"]
    depth = dataset.decode_depth(row["left_depth"], row["depth_scale"])
    conf = dataset.decode_image(row["left_confidence"]) * row["confidence_scale"]
    assert v1["eye"] == "left"  # a pair without right depth is never swapped
    np.testing.assert_array_equal(v1["valid_mask"], depth > 0)
    assert (v1["confidence"][v1["valid_mask"]] >= 0.5 - 1e-4).all() and 0.3 < v1["valid_mask"].mean() < 0.7
    np.testing.assert_allclose(v1["confidence"], conf, atol=1e-6)
    assert v1["source"] == "pseudo" and v1["instance_mask"].dtype == np.int32
    assert not v2["valid_mask"].any() and not v2["depthmap"].any() and not v2["pts3d"].any()


def test_random_access_by_shard_row_group_and_row(planes):
    ds = StereoPairs(planes, resolution=(16, 12))
    files = ds.files
    v1, _ = ds.pair(files[1], 2, 0)  # shard 1 holds rows 5..9; row group 2 is its 5th row
    assert v1["instance"] == "plane-00000009/left"
    assert ds.pair(2, 0, 1)[0]["instance"] == "plane-00000011/left"
    with pytest.raises(IndexError, match="no row 1 of row group 2"):
        ds.pair(0, 2, 1)


def test_aspect_buckets_by_index_tuple_and_closest_aspect(planes):
    ds = StereoPairs(planes, resolution=512)
    assert ds[0][0]["img"].shape == (3, 384, 512)  # 64x48 is 4:3
    assert ds[(0, 4)][0]["img"].shape == (3, 160, 512) and ds[(0, 4)][0]["idx"] == (0, 4, 0)


def test_manifest_split_selects_shards(rendered):
    manifest = json.loads((rendered / "surgical3d.json").read_text())
    for split in ("train", "val", "test"):
        ds = StereoPairs(rendered, split=split, resolution=(16, 12))
        assert len(ds) == manifest["splits"][split]["rows"]
    assert len(StereoPairs(rendered, split=None, resolution=(16, 12))) == manifest["num_rows"]
    with pytest.raises(DatasetError, match="no nosuch shards"):
        StereoPairs(rendered, split="nosuch")


# --------------------------------------------------------------------------------------------
# Mixing


def test_weighted_mix_draws_exact_shares_each_epoch(planes, pseudo):
    ds = StereoPairs(
        [planes, pseudo], resolution=(16, 12), weights=[0.7, 0.3], num_samples=20, names=["synthetic", "pseudo"]
    )
    assert len(ds) == 20
    seen = {}
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        views = [ds[i][0] for i in range(len(ds))]
        names = [v["dataset"] for v in views]
        assert names.count("synthetic") == 14 and names.count("pseudo") == 6
        assert all(v["source"] == n for v, n in zip(views, names))
        # 6 of the 6 pseudo rows, each once; 14 of 15 synthetic rows, none twice.
        ids = [v["instance"] for v in views]
        assert len(set(ids)) == 20
        seen[epoch] = ids
    assert seen[0] != seen[1]
    stream = StereoPairs(
        [planes, pseudo], resolution=(16, 12), weights=[0.7, 0.3], num_samples=40, streaming=True, shuffle_buffer=8
    )
    names = [a["dataset"] for a, _ in stream]
    assert names.count(planes.name) == 28 and names.count(pseudo.name) == 12


# --------------------------------------------------------------------------------------------
# Streaming: workers, ranks, resume


def test_shuffle_buffer_is_a_seeded_permutation():
    rows = np.arange(100)
    a = shuffle_buffer_order(rows, 16, np.random.default_rng(1))
    assert sorted(a.tolist()) == list(range(100)) and not np.array_equal(a, rows)
    np.testing.assert_array_equal(a, shuffle_buffer_order(rows, 16, np.random.default_rng(1)))
    np.testing.assert_array_equal(shuffle_buffer_order(rows, 1, np.random.default_rng(1)), rows)


def _ids(batches) -> list[str]:
    return [s.split("/")[0] for b in batches for s in b[0]["instance"]]


@pytest.mark.parametrize("workers", [0, 2])
def test_ranks_and_workers_visit_every_row_exactly_once(planes, workers):
    expected = sorted(_stored(planes))
    for epoch in (0, 1):
        seen = []
        for rank in range(2):
            ds = StereoPairs(
                planes,
                resolution=(16, 12),
                streaming=True,
                batch_size=2,
                rank=rank,
                world_size=2,
                shuffle_buffer=4,
                seed=5,
            )
            ds.set_epoch(epoch)
            got = _ids(DataLoader(ds, batch_size=2, num_workers=workers))
            assert len(got) == len(ds)
            # The loader's order is the rank's epoch order, whatever the worker count.
            assert got == [f"plane-{r:08d}" for r in ds.epoch_order()]
            seen += got
        assert sorted(seen) == expected


def test_resume_in_process_continues_exactly(planes):
    kw = dict(
        resolution=(16, 12), streaming=True, color_jitter=(0.5, 0.5, 0.5, 0.1), crop="random", seed=2, shuffle_buffer=6
    )
    full = list(StereoPairs(planes, **kw))
    ds = StereoPairs(planes, **kw)
    it = iter(ds)
    head = [next(it) for _ in range(7)]
    state = ds.state_dict()
    assert state["consumed"] == 7 and state["epoch"] == 0
    resumed = StereoPairs(planes, **kw)
    resumed.load_state_dict(json.loads(json.dumps(state)))
    tail = list(resumed)
    assert len(head) + len(tail) == len(full) == 15
    for a, b in zip(head + tail, full):
        assert a[0]["instance"] == b[0]["instance"] and torch.equal(a[0]["img"], b[0]["img"])
        np.testing.assert_array_equal(a[1]["pts3d"], b[1]["pts3d"])


def test_resume_with_workers_from_the_consumed_count(planes):
    kw = dict(resolution=(16, 12), streaming=True, batch_size=2, seed=4, shuffle_buffer=5)
    ds = StereoPairs(planes, **kw)
    ds.set_epoch(3)
    full = _ids(DataLoader(ds, batch_size=2, num_workers=2))
    ds = StereoPairs(planes, **kw)
    ds.set_epoch(3)
    loader = iter(DataLoader(ds, batch_size=2, num_workers=2))
    head = [next(loader) for _ in range(3)]
    del loader
    consumed = int(head[-1][0]["idx"][0][-1]) + 1
    assert consumed == 6
    state = ds.state_dict(consumed=consumed)
    resumed = StereoPairs(planes, **kw)
    resumed.load_state_dict(state)
    tail = _ids(DataLoader(resumed, batch_size=2, num_workers=1))
    assert _ids(head) + tail == full
    resumed.set_epoch(4)  # the next epoch starts from its beginning
    assert len(_ids(DataLoader(resumed, batch_size=2))) == 15


def test_state_dict_refuses_another_configuration(planes):
    ds = StereoPairs(planes, resolution=(16, 12), streaming=True)
    state = ds.state_dict()
    other = StereoPairs(planes, resolution=(16, 12), streaming=True, seed=1)
    with pytest.raises(DatasetError, match="seed was 0 when saved, this dataset has 1"):
        other.load_state_dict(state)


def test_streaming_buckets_share_one_shape_per_batch(planes):
    ds = StereoPairs(planes, resolution=512, streaming=True, batch_size=3, seed=1)
    shapes = [tuple(b[0]["img"].shape[2:]) for b in DataLoader(ds, batch_size=3)]
    assert len(shapes) == 5 and len(set(shapes)) > 1
    assert isinstance(ds, StreamingStereoPairs)


# --------------------------------------------------------------------------------------------
# Bad data


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_truncated_shard_errors_naming_the_file_or_is_skipped(planes, tmp_path, caplog):
    root = _copy(planes, tmp_path / "ds")
    bad = root / "data" / "train-00001-of-00003.parquet"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    with pytest.raises(ShardError) as err:
        StereoPairs(root, resolution=(16, 12))
    assert str(err.value).startswith(f"{bad}: unreadable Parquet (truncated or not Parquet")
    with caplog.at_level(logging.WARNING, logger="surgical3d.data"):
        ds = StereoPairs(root, resolution=(16, 12), on_bad_files="warn")
    assert len(ds) == 10 and any(str(bad) in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="surgical3d.data"):
        assert len(StereoPairs(root, resolution=(16, 12), on_bad_files="skip")) == 10
    assert not caplog.records


def _corrupt_row_group(path: Path, group: int, column: str) -> None:
    meta = pq.ParquetFile(path).metadata.row_group(group)
    col = next(meta.column(i) for i in range(meta.num_columns) if meta.column(i).path_in_schema == f"{column}.bytes")
    data = bytearray(path.read_bytes())
    start = col.data_page_offset
    data[start : start + col.total_compressed_size] = np.random.default_rng(0).bytes(col.total_compressed_size)
    path.write_bytes(bytes(data))


def test_corrupt_row_group_errors_naming_file_and_row_group(planes, tmp_path, caplog):
    root = _copy(planes, tmp_path / "ds")
    bad = root / "data" / "train-00000-of-00003.parquet"
    _corrupt_row_group(bad, 1, "left_image")
    ds = StereoPairs(root, resolution=(16, 12))
    ds[0]  # row group 0 is intact
    with pytest.raises(ShardError, match=rf"^{bad}: row group 1: unreadable \("):
        ds[2]
    with pytest.raises(ShardError, match="row group 1: unreadable"):
        list(StereoPairs(root, resolution=(16, 12), streaming=True))
    with caplog.at_level(logging.WARNING, logger="surgical3d.data"):
        got = [a["instance"] for a, _ in StereoPairs(root, resolution=(16, 12), streaming=True, on_bad_files="warn")]
    assert sorted(got) == sorted(f"plane-{i:08d}/left" for i in range(15) if i not in (2, 3))
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and f"{bad}: row group 1: unreadable" in warnings[0]
    # Map-style with "warn" substitutes the next readable pair.
    assert StereoPairs(root, resolution=(16, 12), on_bad_files="skip")[2][0]["instance"] == "plane-00000004/left"


def test_undecodable_image_names_file_row_group_row_and_column(tmp_path):
    rows = [plane_row(i) for i in range(4)]
    rows[3]["right_image"] = {"bytes": b"not a png", "path": "x.png"}
    path = tmp_path / "data" / "train-00000-of-00001.parquet"
    dataset.write_shard(rows, path, row_group_size=2)
    ds = StereoPairs(tmp_path, resolution=(16, 12))
    with pytest.raises(ShardError) as err:
        ds[3]
    assert str(err.value) == f"{path} row 3: row group 1: right_image not a PNG or JPEG image"
    assert err.value.path == str(path) and err.value.row == 3
    assert [
        a["instance"]
        for a, _ in StereoPairs(tmp_path, resolution=(16, 12), streaming=True, shuffle=False, on_bad_files="skip")
    ] == [f"plane-{i:08d}/left" for i in range(3)]


def test_missing_shard_listed_in_the_manifest(rendered, tmp_path):
    root = _copy(rendered, tmp_path / "ds")
    (root / "data" / "val-00000-of-00001.parquet").unlink()
    with pytest.raises(ShardError, match=r"val-00000-of-00001.parquet: missing shard file"):
        StereoPairs(root, split="val")
    with pytest.raises(DatasetError, match="no readable val rows"):
        StereoPairs(root, split="val", on_bad_files="skip")
