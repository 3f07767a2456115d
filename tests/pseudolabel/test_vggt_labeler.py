"""The vggt labeler: a tiny random VGGT checkpoint through the pipeline on every recording
layout, the metric-scale recovery with heads that return known outputs, the confidence map,
and the checkpoint / option errors."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from test_pseudolabel import pairs  # noqa: F401  (the session fixture)
from test_pseudolabel_helpers import BASELINE_M, rectified_yaml, write_recording

from surgical3d import dataset
from surgical3d.dataset import sha256_file, validate_dataset
from surgical3d.errors import CheckpointError, OptionError
from surgical3d.model.vggt import build_vggt, save_vggt_checkpoint
from surgical3d.pseudolabel import labelers, pseudolabel_dataset
from surgical3d.pseudolabel.labelers.vggt import VGGTLabeler, confidence_from_conf

FAST = {
    "device": "cpu",
    "min_confidence": 0.0,
    "min_valid_fraction": 0.0,
    "max_duplicate_diff": 0.0,
    "max_depth_m": 0.6,
}


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    """A random ``vggt-tiny`` saved in the official ``model.pt`` layout."""
    torch.manual_seed(0)
    return save_vggt_checkpoint(build_vggt("vggt-tiny"), tmp_path_factory.mktemp("vggt") / "vggt-tiny.pt")


def _recording(tmp, pairs, layout="pairs"):  # noqa: F811
    root = tmp / f"in-{layout}"
    write_recording(root / "rec", pairs, layout, "FFV1")
    rectified_yaml(root / "rec" / "calibration.yaml", pairs[0].K)
    return root


def _rows(out):
    return [r for f in sorted((out / "data").glob("*.parquet")) for r in pq.read_table(f).to_pylist()]


# --------------------------------------------------------------------------------------------
# (1) through the pipeline


@pytest.mark.parametrize("layout", ["stacked", "side-by-side", "interlaced", "separate", "pairs"])
def test_tiny_checkpoint_labels_every_layout_with_its_sha(pairs, tmp_path, tiny_ckpt, layout):  # noqa: F811
    root = _recording(tmp_path, pairs[:2], layout)
    out = tmp_path / "out"
    res = pseudolabel_dataset(root, out, labeler="vggt", checkpoint=tiny_ckpt, labeler_options={"max_size": 56}, **FAST)
    assert res["rows"] == 2 and res["skipped"] == 0
    assert validate_dataset(out) == []
    sha = sha256_file(tiny_ckpt)
    manifest = json.loads((out / "surgical3d.json").read_text())
    assert 'labeler = "vggt"' in manifest["recipe"]
    assert f'labeler_identity = "vggt@sha256:{sha}"' in manifest["recipe"]
    for row in _rows(out):
        assert row["labeler"] == f"vggt@sha256:{sha}"
        assert (row["width"], row["height"]) == (192, 160)
        conf = dataset.decode_image(row["left_confidence"])
        assert conf.shape == (160, 192) and conf.dtype == np.uint16
        params = json.loads(row["params"])["labeler"]
        assert params["identity"] == f"vggt@sha256:{sha}"
        assert params["params"]["checkpoint_sha256"] == sha
        assert params["params"]["max_size"] == 56
        stats = params["stats"]
        # 192x160 at a long side of 56: 56 x round(160 * 56/192 / 14) * 14 = 56 x 42.
        assert stats["run_size"] == [56, 42]
        # Whatever a random model predicts, its baseline times the scale is the calibrated one.
        assert stats["metric_scale"] * stats["model_baseline"] == pytest.approx(BASELINE_M, rel=1e-9)


# --------------------------------------------------------------------------------------------
# (2) metric scale


def _axis_angle(axis, angle_deg):
    """(rotation matrix by Rodrigues' formula, the same rotation as an XYZW quaternion)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    th = np.radians(angle_deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k
    return R, np.array([*(a * np.sin(th / 2)), np.cos(th / 2)])


class _Head(torch.nn.Module):
    """Returns fixed outputs whatever the tokens (a stand-in for a trained head)."""

    def __init__(self, *outputs):
        super().__init__()
        self.outputs = outputs

    def forward(self, tokens, images=None, patch_start_idx=None):
        if images is not None:
            assert tuple(images.shape[-2:]) == tuple(self.outputs[0].shape[2:4])
        return list(self.outputs) * 4 if len(self.outputs) == 1 else self.outputs


def _known_vggt(pair, w, h, s, points_baseline=1.0):
    """A tiny VGGT whose camera, depth and point heads return the rendered pair's truth in a
    model unit of 1/s metres, at run size (w, h): frame 0 somewhere in an arbitrary world
    (rotated 7°, centre off the origin), frame 1 turned 1° more (its ``t`` is then no
    longer its centre's offset) with its centre ``B / s`` along frame 0's x axis. The point
    head's frame-1 map puts the right camera ``points_baseline`` times as far."""
    torch.manual_seed(1)
    model = build_vggt("vggt-tiny")
    H, W = pair.depth_m.shape
    # The pixel-centre rescale of the intrinsics and of the depth map, written out here.
    sx, sy = w / W, h / H
    K = np.array([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1]]) @ pair.K
    depth = cv2.resize(pair.depth_m, (w, h), interpolation=cv2.INTER_NEAREST_EXACT).astype(np.float64) / s

    R0, q0 = _axis_angle([0.3, 1.0, -0.2], 7.0)
    R_turn, q_turn = _axis_angle([0.0, 1.0, 0.0], 1.0)
    R1 = R_turn @ R0
    C0 = np.array([0.4, -0.3, 0.2]) / s
    C1 = C0 + R0.T @ np.array([BASELINE_M / s, 0, 0])
    x, y, z, qw = q_turn
    # q1 = q_turn * q0 (Hamilton product, XYZW), scaled: the encoding need not be a unit quaternion.
    v0, w0 = q0[:3], q0[3]
    q1 = np.array([*(qw * v0 + w0 * np.array([x, y, z]) + np.cross([x, y, z], v0)), qw * w0 - np.dot([x, y, z], v0)])
    fov_h = 2 * np.arctan((h / 2) / (1.1 * K[1, 1]))
    fov_w = 2 * np.arctan((w / 2) / (1.1 * K[0, 0]))  # VGGT's focal length 10 % off the calibrated one
    pose = np.stack([np.r_[-R0 @ C0, 1.7 * q0, fov_h, fov_w], np.r_[-R1 @ C1, 0.6 * q1, fov_h, fov_w]])
    model.camera_head = _Head(torch.from_numpy(pose).float()[None])

    d = torch.from_numpy(np.stack([depth, depth])).float()[None, ..., None]
    model.depth_head = _Head(d, torch.full((1, 2, h, w), 3.0))

    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    cam0 = np.stack([(u - K[0, 2]) * depth / K[0, 0], (v - K[1, 2]) * depth / K[1, 1], depth], -1)
    # A right map whose points sit where the left ones are, seen from a camera B' along x:
    # the point head's own geometry, which here agrees with the pose when points_baseline is 1.
    right_cam0 = cam0 + np.array([points_baseline * BASELINE_M / s, 0, 0])
    world = np.stack([cam0, right_cam0]) @ R0 + C0  # R0ᵀ x + C0 for each point: frame 0 to the world
    model.point_head = _Head(torch.from_numpy(world).float()[None], torch.full((1, 2, h, w), 3.0))
    return model.eval()


@pytest.mark.parametrize("s", [7.3, 0.04])
def test_metric_scale_from_the_calibrated_baseline(pairs, s):  # noqa: F811
    """Heads returning known outputs stand in for a trained VGGT here, and only here: what is
    tested is the labeler's scale recovery and resampling, not the network (a random tiny
    model predicts nonsense). The aggregator is the real one."""
    p = pairs[1]
    # 192x160 at a long side of 252: 252 x 210, the same 1.3125 in x and y.
    lab = VGGTLabeler(model=_known_vggt(p, 252, 210, s), max_size=252, device="cpu")
    assert lab.identity == "vggt" and lab.run_size(192, 160) == (252, 210)
    out = lab.label(p.left, p.right, p.K, p.K, BASELINE_M)
    assert out.stats["metric_scale"] == pytest.approx(s, rel=1e-5)
    assert out.stats["model_baseline"] == pytest.approx(BASELINE_M / s, rel=1e-5)
    # The right centre lies along frame 0's x axis, whose world x component is R0[0, 0].
    assert out.stats["right_centre_direction_x"] == pytest.approx(_axis_angle([0.3, 1.0, -0.2], 7.0)[0][0, 0], rel=1e-5)
    assert out.stats["scale_ratio"] == pytest.approx(1.0, rel=1e-4)
    assert out.stats["vggt_fx_over_calibrated"] == pytest.approx(1.1, rel=1e-5)
    m = p.depth_m > 0
    assert m.mean() > 0.5
    # A run size above the input size maps every input pixel back onto its own sample: the
    # metric depth is the ground truth (well within 1 %), in both views.
    np.testing.assert_allclose(out.depth_m[m], p.depth_m[m], rtol=1e-5)
    assert out.depth_right_m is not None
    np.testing.assert_allclose(out.depth_right_m[m], p.depth_m[m], rtol=1e-5)
    np.testing.assert_allclose(out.confidence[m], 1 - 1 / 3.0, rtol=1e-6)
    assert np.all(out.depth_m[~m] == 0) and np.all(out.confidence[~m] == 0)


def test_metric_scale_at_a_smaller_run_size_and_the_points_cross_check(pairs):  # noqa: F811
    """Known head outputs as in the test above (the labeler is tested, not the network)."""
    p = pairs[2]
    # 192x160 at a long side of 98: 98 x round(160 * 98/192 / 14) * 14 = 98 x 84.
    lab = VGGTLabeler(model=_known_vggt(p, 98, 84, 2.5, points_baseline=1.02), max_size=98, device="cpu")
    out = lab.label(p.left, p.right, p.K, p.K, BASELINE_M)
    assert out.stats["run_size"] == [98, 84]
    assert out.stats["metric_scale"] == pytest.approx(2.5, rel=1e-5)
    # The point head puts the right camera 2 % farther: its scale is 2 % smaller, and reported.
    assert out.stats["scale_points"] == pytest.approx(2.5 / 1.02, rel=1e-4)
    assert out.stats["scale_ratio"] == pytest.approx(1 / 1.02, rel=1e-4)
    m = (p.depth_m > 0) & (out.depth_m > 0)
    assert m.mean() > 0.5
    rel = np.abs(out.depth_m[m] - p.depth_m[m]) / p.depth_m[m]
    # Nearest samples of a half-size map: a pixel gets its own depth or a neighbour's, which on
    # these smooth surfaces differs by ~0.1 % (measured median 0.08 %), more only at edges.
    assert np.median(rel) < 0.003
    assert np.mean(rel < 0.01) > 0.95


# --------------------------------------------------------------------------------------------
# (3) confidence


def test_confidence_is_one_minus_one_over_conf():
    c = np.array([1.0, 1.25, 2.0, 4.0, 10.0, 1e6, np.inf])
    np.testing.assert_allclose(confidence_from_conf(c), [0, 0.2, 0.5, 0.75, 0.9, 1 - 1e-6, 1], rtol=1e-6, atol=1e-7)
    grid = np.linspace(1.0, 60.0, 2000)
    assert np.all(np.diff(confidence_from_conf(grid)) > 0)
    # Below 1 never comes out of the model (1 + exp); it and NaN mean "no confidence".
    np.testing.assert_array_equal(confidence_from_conf(np.array([0.5, -3.0, np.nan])), [0, 0, 0])


def test_real_tiny_model_confidence_is_monotone_in_its_depth_conf(pairs, tiny_ckpt):  # noqa: F811
    p = pairs[0]
    lab = VGGTLabeler(checkpoint=tiny_ckpt, max_size=56, device="cpu")
    raw = lab.predict(p.left, p.right)
    assert raw["depth_conf"].shape == (2, 42, 56) and raw["depth_conf"].min() >= 1.0
    out = lab.label(p.left, p.right, p.K, p.K, BASELINE_M)
    c = cv2.resize(raw["depth_conf"][0], (192, 160), interpolation=cv2.INTER_NEAREST_EXACT).astype(np.float64)
    assert out.confidence.shape == (160, 192) and out.confidence.dtype == np.float32
    np.testing.assert_allclose(out.confidence, 1 - 1 / c, rtol=1e-5, atol=1e-6)
    order = np.argsort(c, axis=None, kind="stable")
    assert np.all(np.diff(out.confidence.ravel()[order]) >= 0)
    assert c.max() > c.min()  # the map is not flat, so the order says something


# --------------------------------------------------------------------------------------------
# (4) errors


def test_checkpoint_and_option_errors(pairs, tmp_path, tiny_ckpt):  # noqa: F811
    from surgical3d.model import build, save_checkpoint

    root = _recording(tmp_path, pairs[:1])
    with pytest.raises(OptionError) as e:
        pseudolabel_dataset(root, tmp_path / "o1", labeler="vggt")
    assert str(e.value) == "--checkpoint = None: the vggt labeler needs a checkpoint"

    torch.manual_seed(0)
    mast3r = save_checkpoint(build("tiny"), tmp_path / "mast3r.pth")
    with pytest.raises(CheckpointError) as e:
        pseudolabel_dataset(root, tmp_path / "o2", labeler="vggt", checkpoint=mast3r, device="cpu")
    assert str(e.value) == (
        f"{mast3r}: not a VGGT checkpoint (it has no aggregator.camera_token); "
        "a MASt3R / DUSt3R checkpoint goes to --labeler geometry"
    )

    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError) as e:
        labelers.create("vggt", checkpoint=missing, device="cpu")
    assert str(e.value) == f"{missing}: no such checkpoint file"
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError) as e:
        labelers.create("vggt", checkpoint=empty, device="cpu")
    assert str(e.value) == f"{empty}: empty file (0 bytes), not a checkpoint"

    torch.manual_seed(0)
    no_depth = save_vggt_checkpoint(build_vggt("vggt-tiny", enable_depth=False), tmp_path / "no-depth.pt")
    with pytest.raises(CheckpointError) as e:
        labelers.create("vggt", checkpoint=no_depth, device="cpu")
    assert str(e.value) == f"{no_depth}: VGGT without depth_head: the vggt labeler needs both"

    for size, rule in ((100, "must be a multiple of the patch 14"), (7, "must be an integer >= 14")):
        with pytest.raises(OptionError) as e:
            labelers.create("vggt", checkpoint=tiny_ckpt, device="cpu", max_size=size)
        assert str(e.value) == f"labeler_options.max_size = {size}: {rule}"
    with pytest.raises(OptionError) as e:
        pseudolabel_dataset(root, tmp_path / "o3", labeler="vggt", checkpoint=tiny_ckpt, labeler_options={"w": 1})
    assert str(e.value) == (
        "--labeler = 'vggt': bad labeler options: VGGTLabeler.__init__() got an unexpected keyword argument 'w'"
    )
    assert not (tmp_path / "o1").exists()  # refused before anything is written


def test_the_cli_refuses_a_mast3r_checkpoint_in_one_line(pairs, tmp_path):  # noqa: F811
    from helpers import cli

    from surgical3d.model import build, save_checkpoint

    root = _recording(tmp_path, pairs[:1])
    torch.manual_seed(0)
    mast3r = save_checkpoint(build("tiny"), tmp_path / "mast3r.pth")
    res = cli("pseudolabel", str(root), "--out", str(tmp_path / "o"), "--labeler", "vggt", "--checkpoint", str(mast3r))
    assert res.returncode == 2
    assert res.stderr.strip() == (
        f"error: {mast3r}: not a VGGT checkpoint (it has no aggregator.camera_token); "
        "a MASt3R / DUSt3R checkpoint goes to --labeler geometry"
    )


def test_the_geometry_labeler_refuses_a_vggt_checkpoint_in_one_line(tiny_ckpt):
    from surgical3d.pseudolabel.labelers.geometry import GeometryLabeler

    with pytest.raises(CheckpointError) as e:
        GeometryLabeler(checkpoint=tiny_ckpt, device="cpu")
    assert str(e.value) == f"{tiny_ckpt}: a VGGT checkpoint; it goes to --labeler vggt"


# --------------------------------------------------------------------------------------------
# Speed


@pytest.mark.slow
def test_frames_per_second_at_518_wide_on_cpu(pairs, tiny_ckpt, capsys):  # noqa: F811
    """Frames/s of the labeler at VGGT's 518-wide input with ``vggt-tiny`` on the CPU (printed)."""
    p = pairs[0]
    lab = VGGTLabeler(checkpoint=tiny_ckpt, device="cpu")
    assert lab.run_size(192, 160) == (518, 434)
    lab.label(p.left, p.right, p.K, p.K, BASELINE_M)  # warm-up
    n, t0 = 3, time.perf_counter()
    for _ in range(n):
        lab.label(p.left, p.right, p.K, p.K, BASELINE_M)
    fps = n / (time.perf_counter() - t0)
    with capsys.disabled():
        print(
            f"\nvggt labeler, vggt-tiny, 518x434 run size, CPU ({torch.get_num_threads()} threads): {fps:.3f} frames/s"
        )
    assert fps > 0
