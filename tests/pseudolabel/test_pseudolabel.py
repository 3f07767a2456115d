"""Pseudo-labelling: rendered stereo pairs with known depth, written as "real" recordings in
every layout with calibration files, labelled with sgbm and compared with the ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_pseudolabel_helpers import (
    BASELINE_M,
    depth_errors,
    rectified_yaml,
    render_pairs,
    write_opencv_yaml,
    write_recording,
    write_video,
)

from surgical3d import dataset
from surgical3d.dataset import validate_dataset
from surgical3d.errors import DatasetError, OptionError, VideoError
from surgical3d.pseudolabel import CalibrationError, labelers, pseudolabel_dataset
from surgical3d.pseudolabel.rectify import rectify_calibration

FAST = {"min_valid_fraction": 0.0, "max_duplicate_diff": 0.0}


@pytest.fixture(scope="session")
def pairs(renderer_factory, tmp_path_factory):
    """Six rendered rectified pairs of one rig (192x160, fx 150.7 px, baseline 5 mm)."""
    return render_pairs(renderer_factory, tmp_path_factory.mktemp("pl-tex"))


def _rows(out: Path) -> list[dict]:
    return [r for f in sorted((out / "data").glob("*.parquet")) for r in pq.read_table(f).to_pylist()]


def _recording(tmp: Path, pairs, layout: str, fourcc: str = "FFV1") -> Path:
    root = tmp / f"in-{layout}"
    write_recording(root / "rec", pairs, layout, fourcc)
    rectified_yaml(root / "rec" / "endoscope_calibration.yaml", pairs[0].K)
    return root


@pytest.mark.parametrize("layout", ["stacked", "side-by-side", "interlaced", "separate", "pairs"])
def test_sgbm_labels_every_layout_close_to_ground_truth(pairs, tmp_path, layout):
    root = _recording(tmp_path, pairs, layout)
    out = tmp_path / "out"
    res = pseudolabel_dataset(root, out, **FAST)
    assert res["rows"] == len(pairs) and res["skipped"] == 0
    assert validate_dataset(out) == []
    manifest = json.loads((out / "surgical3d.json").read_text())
    assert manifest["source"] == "pseudo" and manifest["num_rows"] == len(pairs)
    assert 'labeler = "sgbm"' in manifest["recipe"]
    kept_err, all_err, signed_err = [], [], []
    sgbm = labelers.create("sgbm")
    for row in _rows(out):
        assert row["source"] == "pseudo" and row["labeler"] == "sgbm"
        assert row["source_video"].startswith("rec/")
        K = np.asarray(row["left_K"]).reshape(3, 3)
        np.testing.assert_allclose(K, pairs[0].K, rtol=1e-6, atol=1e-6)
        assert row["baseline_m"] == pytest.approx(BASELINE_M, rel=1e-9)
        gt = pairs[row["frame_index"]].depth_m
        depth = dataset.decode_depth(row["left_depth"], row["depth_scale"])
        conf = dataset.decode_image(row["left_confidence"]).astype(float) * row["confidence_scale"]
        params = json.loads(row["params"])
        assert params["threshold"] == 0.5 and params["filter"]["depth_range_m"] == [0.02, 0.25]
        assert np.all(conf[depth > 0] >= 0.5 - 1e-4)  # the full map is stored, the filter is recorded
        kept_err.append(depth_errors(depth, gt))
        both = (depth > 0) & (gt > 0)
        signed_err.append((depth[both] - gt[both]) / gt[both])
        left, right = dataset.decode_image(row["left_image"]), dataset.decode_image(row["right_image"])
        all_err.append(depth_errors(sgbm.label(left, right, K, K, row["baseline_m"]).depth_m, gt))
    kept, every = np.concatenate(kept_err), np.concatenate(all_err)
    signed = np.concatenate(signed_err)
    # Measured on these renders (every layout alike, all lossless; 2026-12-25, seamless textures
    # and organs settled on the bed): 66.3 % of pixels kept, relative error median 1.15 %, mean
    # 1.88 %, signed median -0.53 %. The signed median is SGBM's subpixel bias on these scenes,
    # -0.4 to -0.9 % per frame (before the organs settled, one frame's view gave +0.3 % and all
    # six -0.31 %; an older comment here said +0.05 %), so its 1 % bound catches a baseline or
    # focal length error of 1.5 % or more, not 1 %; the median and mean break for a disparity
    # off by a pixel or a wrong rectified K, the coverage for a filter that drops too much.
    assert kept.size > 0.35 * len(pairs) * pairs[0].depth_m.size
    assert np.median(kept) < 0.02
    assert kept.mean() < 0.045
    assert abs(np.median(signed)) < 0.01
    # The filter helps: lower mean error and fewer gross errors (measured: mean 1.9 % vs 3.2 %,
    # > 5 % off on 4.4 % vs 10.8 % of pixels; the renders before the own rasteriser gave 5.3 % vs
    # 8.4 %, 21 % vs 28 %: SGBM itself does better on them now, the filter's share is smaller).
    assert kept.mean() < 0.9 * every.mean()
    assert np.mean(kept > 0.05) < 0.9 * np.mean(every > 0.05)


def test_lossy_video_still_labels_and_validates(pairs, tmp_path):
    root = _recording(tmp_path, pairs, "stacked", fourcc="MJPG")
    out = tmp_path / "out"
    res = pseudolabel_dataset(root, out, **FAST)
    assert res["rows"] == len(pairs)
    assert validate_dataset(out) == []
    errs = np.concatenate(
        [
            depth_errors(dataset.decode_depth(r["left_depth"], r["depth_scale"]), pairs[r["frame_index"]].depth_m)
            for r in _rows(out)
        ]
    )
    # JPEG blocks on textureless renders pull disparities to the block grid. Measured: median
    # 4.03 %, mean 8.29 % (lossless: 1.77 %, 3.89 %).
    assert np.median(errs) < 0.05
    assert errs.mean() < 0.1


def test_rectification_makes_epipolar_lines_horizontal(pairs, tmp_path):
    """Raw views with a residual rotation and distortion, rectified with their calibration."""
    import cv2

    from surgical3d.pseudolabel import load_calibration
    from surgical3d.stereo_rig import backproject, rotation_xyz_deg

    p = pairs[5]
    Hh, Ww = p.left.shape[:2]
    K_raw = p.K.copy()
    K_raw[0, 0] = K_raw[1, 1] = p.K[0, 0] * 1.2
    K_raw[0, 2] += 3.0
    K_raw[1, 2] -= 2.0
    D = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    Rl, Rr = rotation_xyz_deg(0.6, -0.5, 0.4), rotation_xyz_deg(-0.6, 0.7, -0.5)  # raw → rendered frame
    c_r = np.array([BASELINE_M, 0.0, 0.0])

    def raw_view(img, R):
        u, v = np.meshgrid(np.arange(Ww, dtype=np.float64), np.arange(Hh, dtype=np.float64))
        pts = np.stack([u, v], -1).reshape(-1, 1, 2)
        m = cv2.undistortPoints(pts, K_raw, D, R=R, P=p.K).reshape(Hh, Ww, 2).astype(np.float32)
        return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)

    raw_l, raw_r = raw_view(p.left, Rl), raw_view(p.right, Rr)
    R, T = Rr.T @ Rl, -Rr.T @ c_r  # OpenCV: X_right = R X_left + T
    cal = write_opencv_yaml(tmp_path / "endoscope_calibration.yaml", K_raw, D, K_raw, D, R, T * 1e3, (Ww, Hh))
    rect = rectify_calibration(load_calibration(cal), (Ww, Hh))
    assert rect.baseline_m == pytest.approx(BASELINE_M, rel=1e-6)

    # Exact correspondences: every rendered surface point lands on the same row in both views.
    X = backproject(p.depth_m.astype(np.float64), p.K).reshape(-1, 3)[p.depth_m.ravel() > 0]
    ql = (rect.K_left @ (rect.R_left @ Rl.T @ X.T)).T
    qr = (rect.K_right @ (rect.R_right @ Rr.T @ (X - c_r).T)).T
    ql, qr = ql[:, :2] / ql[:, 2:], qr[:, :2] / qr[:, 2:]
    inside = (ql[:, 0] >= 0) & (ql[:, 0] < Ww) & (ql[:, 1] >= 0) & (ql[:, 1] < Hh)
    assert inside.mean() > 0.5 and np.abs(ql[inside, 1] - qr[inside, 1]).max() < 0.01

    # Matched image features on the rectified pair: horizontal epipolar lines.
    left, right = rect.apply(raw_l, raw_r)

    def vertical_errors(a, b):
        ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (a, b))
        pts = cv2.goodFeaturesToTrack(ga, 400, 0.005, 4, mask=cv2.erode((ga > 0).astype(np.uint8), np.ones((9, 9))))
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(ga, gb, pts, None, winSize=(21, 21), maxLevel=3)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(gb, ga, nxt, None, winSize=(21, 21), maxLevel=3)
        ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - pts, axis=-1).ravel() < 0.5)
        assert ok.sum() >= 15
        return np.abs(nxt[ok, 0, 1] - pts[ok, 0, 1])

    before, after = vertical_errors(raw_l, raw_r), vertical_errors(left, right)
    assert np.median(before) > 1.5
    assert np.median(after) <= 0.5


def test_bad_inputs_give_one_clear_error(pairs, tmp_path):
    # No calibration.
    root = tmp_path / "nocal"
    write_recording(root / "rec", pairs[:2], "stacked", "FFV1")
    with pytest.raises(CalibrationError) as e:
        pseudolabel_dataset(root, tmp_path / "o1")
    assert str(e.value) == (
        f"{root / 'rec' / 'rgb.avi'}: no calibration found beside it or in its parent folders; "
        "pass --calibration FILE, or --assume-rectified --fx F --baseline-m B"
    )
    # Mismatched left / right lengths.
    root = tmp_path / "mismatch"
    (root / "rec").mkdir(parents=True)
    write_video(root / "rec" / "left.avi", [p.left for p in pairs], "FFV1")
    write_video(root / "rec" / "right.avi", [p.right for p in pairs[:5]], "FFV1")
    rectified_yaml(root / "rec" / "calibration.yaml", pairs[0].K)
    with pytest.raises(VideoError) as e:
        pseudolabel_dataset(root, tmp_path / "o2")
    assert str(e.value) == f"{root / 'rec' / 'left.avi'}: left has 6 frames but right.avi has 5"
    # Empty and truncated videos.
    root = tmp_path / "empty"
    (root / "rec").mkdir(parents=True)
    (root / "rec" / "rgb.avi").write_bytes(b"")
    rectified_yaml(root / "rec" / "calibration.yaml", pairs[0].K)
    with pytest.raises(VideoError) as e:
        pseudolabel_dataset(root, tmp_path / "o3")
    assert str(e.value) == f"{root / 'rec' / 'rgb.avi'}: cannot open: not a video OpenCV can read"
    root = _recording(tmp_path, pairs, "stacked")
    video = root / "rec" / "rgb.avi"
    video.write_bytes(video.read_bytes()[: int(video.stat().st_size * 0.6)])
    with pytest.raises(VideoError) as e:
        pseudolabel_dataset(root, tmp_path / "o4")
    assert str(e.value).startswith(f"{video} frame ") and "truncated: only " in str(e.value)
    assert str(e.value).endswith(" of the 6 frames in its header decode")
    # Unknown layout: a mono video.
    root = tmp_path / "mono"
    (root / "rec").mkdir(parents=True)
    write_video(root / "rec" / "mono.avi", [pairs[0].left] * 2, "FFV1")
    rectified_yaml(root / "rec" / "calibration.yaml", pairs[0].K)
    with pytest.raises(VideoError) as e:
        pseudolabel_dataset(root, tmp_path / "o5")
    assert str(e.value) == (
        f"{root / 'rec' / 'mono.avi'}: cannot tell the stereo layout of a 192x160 video; "
        "pass --layout stacked|side-by-side|interlaced"
    )
    with pytest.raises(OptionError) as e:
        pseudolabel_dataset(root, tmp_path / "o6", layout="diagonal")
    assert str(e.value) == (
        "--layout = 'diagonal': unknown layout (known: auto, stacked, side-by-side, interlaced, separate, pairs)"
    )
    with pytest.raises(OptionError) as e:
        pseudolabel_dataset(root, tmp_path / "o7", labeler="nope")
    assert str(e.value) == "--labeler = 'nope': unknown labeler (known: geometry, sgbm, vggt)"
    with pytest.raises(DatasetError) as e:
        pseudolabel_dataset(tmp_path / "missing", tmp_path / "o8")
    assert str(e.value) == f"{tmp_path / 'missing'}: no such file or folder"


def test_skip_bad_files_counts_them_and_labels_the_rest(pairs, tmp_path):
    root = _recording(tmp_path, pairs[:3], "pairs")
    (root / "broken").mkdir()
    (root / "broken" / "rgb.mp4").write_bytes(b"not a video")
    write_recording(root / "uncalibrated", pairs[:2], "side-by-side", "FFV1")
    rectified_yaml(root / "broken" / "calibration.yaml", pairs[0].K)
    out = tmp_path / "out"
    res = pseudolabel_dataset(root, out, on_bad_files="skip", **FAST)
    assert res["skipped"] == 2 and res["rows"] == 3
    assert sorted(s["path"] for s in res["skipped_inputs"]) == ["broken/rgb.mp4", "uncalibrated/stereo.avi"]
    manifest = json.loads((out / "surgical3d.json").read_text())
    assert len(manifest["skipped_inputs"]) == 2
    assert validate_dataset(out) == []


def test_resume_labels_only_new_recordings_and_refuses_other_options(pairs, tmp_path):
    root = tmp_path / "in"
    write_recording(root / "a", pairs[:3], "pairs")
    rectified_yaml(root / "calibration.yaml", pairs[0].K)  # found in the parent folder
    out = tmp_path / "out"
    first = pseudolabel_dataset(root, out, **FAST)
    shard = {p.name: p.read_bytes() for p in (out / "data").glob("*.parquet")}
    write_recording(root / "b", pairs[3:], "stacked", "FFV1")
    ticks = []
    second = pseudolabel_dataset(root, out, progress=lambda n, t: ticks.append((n, t)), **FAST)
    assert first["rows"] == 3 and second["resumed"] == 1 and second["rows"] == 6
    assert ticks[0] == (0, 3) and sum(n for n, _ in ticks) == 3
    assert next(iter(shard.values())) in {p.read_bytes() for p in (out / "data").glob("*.parquet")}
    assert validate_dataset(out) == []
    with pytest.raises(DatasetError) as e:
        pseudolabel_dataset(root, out, min_confidence=0.9, **FAST)
    assert "holds pseudo-labels made with other options" in str(e.value)
    res = pseudolabel_dataset(root, out, min_confidence=0.9, overwrite=True, **FAST)
    assert res["resumed"] == 0


def test_frame_selection_skips_blurry_and_duplicate_frames(pairs, tmp_path):
    import cv2

    frames = [pairs[0], pairs[0], pairs[1], pairs[2], pairs[3], pairs[4]]
    blurred = type(pairs[2])(
        cv2.GaussianBlur(pairs[2].left, (0, 0), 4),
        cv2.GaussianBlur(pairs[2].right, (0, 0), 4),
        pairs[2].depth_m,
        pairs[2].K,
    )
    frames[3] = blurred
    root = tmp_path / "in"
    write_recording(root / "rec", frames, "stacked", "FFV1")
    rectified_yaml(root / "rec" / "calibration.yaml", pairs[0].K)
    res = pseudolabel_dataset(root, tmp_path / "out", min_valid_fraction=0.0, min_sharpness=50.0)
    assert res["dropped"]["duplicate"] == 1 and res["dropped"]["blurry"] == 1 and res["rows"] == 4
    res = pseudolabel_dataset(root, tmp_path / "out2", every=2, **FAST)
    assert sorted(r["frame_index"] for r in _rows(tmp_path / "out2")) == [0, 2, 4] and res["frames"] == 3
    res = pseudolabel_dataset(root, tmp_path / "out3", per_second=5, **FAST)  # the videos are 10 fps
    assert res["frames"] == 3
    # A frame keeping too few pixels is dropped.
    res = pseudolabel_dataset(root, tmp_path / "out4", min_valid_fraction=0.99, max_duplicate_diff=0.0)
    assert res["rows"] == 0 and res["dropped"]["few_valid_pixels"] + res["dropped"]["blurry"] == 6


def test_assume_rectified_and_quantile_filter(pairs, tmp_path):
    root = tmp_path / "in"
    write_recording(root / "rec", pairs[:3], "side-by-side", "FFV1")
    with pytest.raises(OptionError) as e:
        pseudolabel_dataset(root, tmp_path / "o", assume_rectified=True)
    assert str(e.value) == "--assume-rectified = True: needs --fx and --baseline-m"
    out = tmp_path / "out"
    fx = float(pairs[0].K[0, 0])
    pseudolabel_dataset(
        root,
        out,
        assume_rectified=True,
        fx=fx,
        baseline_m=BASELINE_M,
        cx=float(pairs[0].K[0, 2]),
        cy=float(pairs[0].K[1, 2]),
        min_confidence=0.0,
        confidence_quantile=0.5,
        **FAST,
    )
    for row in _rows(out):
        params = json.loads(row["params"])
        conf = dataset.decode_image(row["left_confidence"]).astype(float) * row["confidence_scale"]
        assert params["threshold"] > 0 and params["filter"]["confidence_quantile"] == 0.5
        np.testing.assert_allclose(np.asarray(row["left_K"]).reshape(3, 3), pairs[0].K, atol=1e-9)
        matched = conf > 0
        depth = dataset.decode_depth(row["left_depth"], row["depth_scale"])
        assert (depth > 0).sum() <= 0.55 * matched.sum()


def test_the_cli_labels_a_folder_and_names_a_missing_calibration(pairs, tmp_path):
    from helpers import cli

    videos = tmp_path / "real_videos"
    rec = _recording(videos, pairs, "stacked")
    out = tmp_path / "real"
    res = cli("-q", "pseudolabel", str(videos), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip().endswith("pairs in the dataset")
    assert cli("validate", str(out)).returncode == 0
    bare = tmp_path / "bare"
    bare.mkdir()
    video = next(p for p in rec.parent.rglob("*") if p.suffix in (".mkv", ".avi", ".mp4"))
    (bare / video.name).write_bytes(video.read_bytes())
    res = cli("pseudolabel", str(bare), "--out", str(tmp_path / "o2"))
    assert res.returncode == 2
    assert res.stderr.strip() == (
        f"error: {bare / video.name}: no calibration found beside it or in its parent folders; "
        "pass --calibration FILE, or --assume-rectified --fx F --baseline-m B"
    )
    res = cli("pseudolabel", str(videos), "--out", str(tmp_path / "o3"), "--labeler", "nope")
    assert res.returncode == 2
    assert res.stderr.strip() == "error: --labeler = 'nope': unknown labeler (known: geometry, sgbm, vggt)"


def test_mask_instruments_drops_a_grey_instrument_and_keeps_it_without(pairs, tmp_path):
    """A textured grey patch (saturation 0, like steel) with a true disparity of 15 px pasted
    into both views: SGBM matches it, so without the mask its pixels are kept at the right
    depth; ``--mask instruments`` drops every one of them, and the reddish tissue stays."""
    from typer.testing import CliRunner

    from surgical3d.cli import app

    rng = np.random.default_rng(7)
    d, (y0, x0, h, w) = 15, (50, 90, 50, 60)
    grey = rng.integers(60, 200, (h, w + d)).astype(np.uint8)
    grey = np.repeat(grey[..., None], 3, -1)
    frames = []
    for p in pairs[:3]:
        left, right = p.left.copy(), p.right.copy()
        left[y0 : y0 + h, x0 : x0 + w] = grey[:, :w]
        right[y0 : y0 + h, x0 - d : x0 - d + w] = grey[:, :w]
        frames.append(type(p)(left, right, p.depth_m, p.K))
    root = tmp_path / "in"
    write_recording(root / "rec", frames, "pairs")
    rectified_yaml(root / "rec" / "calibration.yaml", pairs[0].K)
    z = float(pairs[0].K[0, 0]) * BASELINE_M / d
    patch = np.zeros(pairs[0].depth_m.shape, bool)
    patch[y0 : y0 + h, x0 : x0 + w] = True
    for masks in (["--mask", "specular"], ["--mask", "instruments"]):
        out = tmp_path / masks[1]
        args = ["pseudolabel", str(root), "--out", str(out), "-q", "--min-valid-fraction", "0", *masks]
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 0, res.output
        for row in _rows(out):
            depth = dataset.decode_depth(row["left_depth"], row["depth_scale"])
            on, off = depth[patch], depth[~patch & (pairs[row["frame_index"]].depth_m > 0)]
            if masks[1] == "specular":
                assert np.mean(on > 0) > 0.9
                assert np.median(np.abs(on[on > 0] - z) / z) < 0.02
            else:
                assert not on.any()
                assert json.loads(row["params"])["masked_fraction"] >= patch.mean()
            # Measured: the patch kept on 99.5-100 % without the mask, 0 % with it; the rest of
            # the scene kept on 34.5-37.9 % without, 29.6-34.0 % with (the renders hold grey
            # instruments of their own).
            assert np.mean(off > 0) > 0.25
