"""Pseudo-labelling speed and accuracy: ``sgbm`` at 1280x1024 (SCARED's size) on rendered
stereo videos with known depth, beside bare OpenCV SGBM calls on the same rectified frames.

    python benchmarks/pseudolabel.py [--frames 4] [--width 1280 --height 1024]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
# The test helpers that render pairs with known depth (tests/pseudolabel/) and what they import
# (tests/helpers.py).
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "pseudolabel")]


def render(width: int, height: int, n: int, tmp: Path):
    """``n`` rendered pairs of one rig at width x height (see tests/pseudolabel/test_pseudolabel_helpers.py)."""
    import test_pseudolabel_helpers as ph

    from surgical3d.synth import StageRenderer

    ph.W, ph.H = width, height
    ph.OVERRIDES[:2] = [f"render.width={width}", f"render.height={height}"]
    return ph.render_pairs(lambda w, h: StageRenderer(w, h), tmp, n)


def run(pairs, tmp: Path, name: str, **options):
    """Write a stacked lossless video + calibration, pseudo-label it; (seconds, rows, errors)."""
    import test_pseudolabel_helpers as ph

    from surgical3d import dataset
    from surgical3d.pseudolabel import pseudolabel_dataset

    root = tmp / f"in-{name}"
    ph.write_recording(root / "rec", pairs, "stacked", "FFV1")
    ph.rectified_yaml(root / "rec" / "calibration.yaml", pairs[0].K)
    out = tmp / f"out-{name}"
    t = time.perf_counter()
    pseudolabel_dataset(root, out, min_valid_fraction=0.0, max_duplicate_diff=0.0, **options)
    secs = time.perf_counter() - t
    rows = [r for f in sorted((out / "data").glob("*.parquet")) for r in pq.read_table(f).to_pylist()]
    kept, errs = [], []
    for r in rows:
        d = dataset.decode_depth(r["left_depth"], r["depth_scale"])
        gt = pairs[r["frame_index"]].depth_m
        kept.append(json.loads(r["params"])["kept_fraction"])
        errs.append(ph.depth_errors(d, gt))
    return secs, rows, np.array(kept), np.concatenate(errs)


def grey_pair(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The grey images the sgbm labeler matches (and so the bare calls it is compared with)."""
    import cv2

    return cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)


def bare(pairs, rows, right_pass: bool) -> float:
    """Seconds per frame of bare cv2.StereoSGBM calls (same settings) on the rectified frames,
    grey as the labeler matches them (the conversion counted)."""
    from surgical3d import dataset
    from surgical3d.pseudolabel import labelers

    lab = labelers.create("sgbm")
    imgs = [(dataset.decode_image(r["left_image"]), dataset.decode_image(r["right_image"])) for r in rows]
    K = np.asarray(rows[0]["left_K"]).reshape(3, 3)
    W = imgs[0][0].shape[1]
    m = lab.matcher(*lab.disparity_range(K[0, 0], rows[0]["baseline_m"], width=W))
    t = time.perf_counter()
    for left, right in imgs:
        gl, gr = grey_pair(left, right)
        m.compute(gl, gr)
        if right_pass:
            m.compute(np.ascontiguousarray(gr[:, ::-1]), np.ascontiguousarray(gl[:, ::-1]))
    return (time.perf_counter() - t) / len(imgs)


def per_frame(pairs, rows, right_pass: str, repeats: int = 2) -> tuple[float, float, float, float]:
    """Median seconds per frame, interleaved so that machine load hits all four alike: our
    per-frame work (rectify, label, filter, encode the row), the labelling alone (the labeler,
    masks and filter: ``label_frame``), one bare cv2 SGBM call, and the
    two bare calls (left + mirrored right) the consistency check needs, on grey images with the
    labeler's disparity range."""
    import test_pseudolabel_helpers as ph

    from surgical3d.pseudolabel import labelers
    from surgical3d.pseudolabel.calibration import load_calibration
    from surgical3d.pseudolabel.pipeline import PseudolabelOptions, label_frame, make_row
    from surgical3d.pseudolabel.rectify import rectify_calibration

    tmp = Path(tempfile.mkdtemp())
    K = pairs[0].K
    H, W = pairs[0].left.shape[:2]
    rect = rectify_calibration(load_calibration(ph.rectified_yaml(tmp / "c.yaml", K)), (W, H))
    lab = labelers.create("sgbm", right_pass=right_pass)
    opts = PseudolabelOptions(min_valid_fraction=0.0)
    m = lab.matcher(*lab.disparity_range(K[0, 0], rect.baseline_m, width=W))
    ours, labelling, one, two = [], [], [], []
    for _ in range(repeats):
        for p in pairs:
            t = time.perf_counter()
            left, right = rect.apply(p.left, p.right)
            t_label = time.perf_counter()
            label, keep, _thr, _ = label_frame(left, right, rect, lab, opts)
            labelling.append(time.perf_counter() - t_label)
            make_row(
                "k",
                "v",
                0,
                left,
                right,
                np.where(keep, label.depth_m, 0),
                label.confidence,
                rect,
                "sgbm",
                {},
                "0",
                "png",
            )
            ours.append(time.perf_counter() - t)
            t = time.perf_counter()
            gl, gr = grey_pair(p.left, p.right)
            m.compute(gl, gr)
            one.append(time.perf_counter() - t)
            m.compute(np.ascontiguousarray(gr[:, ::-1]), np.ascontiguousarray(gl[:, ::-1]))
            two.append(time.perf_counter() - t)
    return float(np.median(ours)), float(np.median(labelling)), float(np.median(one)), float(np.median(two))


def main() -> None:
    import cv2

    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    args = ap.parse_args()
    print(f"opencv {cv2.__version__}, {cv2.getNumThreads()} threads")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for W, H, n in ((args.width, args.height, args.frames), (192, 160, 6)):
            t = time.perf_counter()
            pairs = render(W, H, n, tmp / f"tex{W}")
            print(f"\n{W}x{H}: rendered {n} pairs in {time.perf_counter() - t:.1f} s")
            for name, opts in (("full", {}), ("half", {"labeler_options": {"right_pass": "half"}})):
                secs, rows, kept, errs = run(pairs, tmp / f"{W}", name, **opts)
                per = secs / len(rows)
                one, two = bare(pairs, rows, False), bare(pairs, rows, True)
                print(
                    f"  sgbm right_pass={name}: {1 / per:6.2f} frames/s ({per * 1e3:7.1f} ms/frame end to end: "
                    f"decode, rectify, label, filter, encode, write)"
                )
                print(f"    bare cv2 SGBM, left only: {one * 1e3:7.1f} ms  -> ratio {per / one:4.2f}x")
                print(f"    bare cv2 SGBM, left + mirrored right: {two * 1e3:7.1f} ms  -> ratio {per / two:4.2f}x")
                ours, lab_s, b1, b2 = per_frame(pairs, rows, name)
                print(
                    f"    per-frame work alone (interleaved medians): ours {ours * 1e3:7.1f} ms, bare left "
                    f"{b1 * 1e3:7.1f} ms ({ours / b1:4.2f}x), bare left + right {b2 * 1e3:7.1f} ms ({ours / b2:4.2f}x)"
                )
                print(
                    f"    labelling alone (labeler, masks, filter): {lab_s * 1e3:7.1f} ms = {lab_s / b2:4.2f}x "
                    f"the bare left + right calls"
                )
                print(
                    f"    kept fraction {kept.mean():.3f} (min {kept.min():.3f}); kept-pixel |rel depth error| "
                    f"median {np.median(errs):.4f}, mean {errs.mean():.4f}, >5 %: {np.mean(errs > 0.05):.3f}"
                )


if __name__ == "__main__":
    main()
