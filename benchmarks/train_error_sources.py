"""Where a checkpoint's held-out depth error comes from, and what a coarse prediction could reach.

Run ``python benchmarks/train_error_sources.py CHECKPOINT DATA... [--resolution 128x96]``.
View-1 depth of every pair of DATA (all shards, centre crop) at the resolution, median scaled per
image as ``surgical3d evaluate`` does. Prints the share of the AbsRel error of depth-edge pixels
(3x3 morphological gradient > 5 % of the depth) and of the near / middle / far third of each
image's depth, and per-image mean AbsRel of the model, of the model given view 1 as both views (no disparity: if
it is no worse, the model does not use stereo), of the constant-median predictor and of two
oracles: the ground truth itself averaged down to one value per 16-px token (and per 8-px cell)
and upsampled bilinearly; and the median over images of the least-squares slope of log predicted
on log true depth (1: the depth range is right; below 1: the prediction flattens it), with the
AbsRel of the prediction stretched back to slope 1. The oracle says how much of the error the coarseness of the token grid
forces; a model far above it is limited by what it infers, not by its output resolution.
Figures only, no assertions.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from surgical3d.data import StereoPairs
from surgical3d.evaluate.run import load_model


def _scaled(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return pred * np.median(gt[valid]) / np.median(pred[valid])


def _batch(view: dict) -> dict:
    return {
        "img": view["img"][None],
        "true_shape": torch.as_tensor(view["true_shape"])[None],
        "instance": [view["instance"]],
    }


#: Smallest slope of log predicted on log true depth that the stretched figure undoes.
MIN_SLOPE = 0.1


def main() -> None:
    import cv2

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("data", nargs="+", help="held-out datasets or shard globs")
    parser.add_argument("--resolution", default="128x96")
    args = parser.parse_args()
    W, H = (int(v) for v in args.resolution.split("x"))
    torch.set_num_threads(1)
    net, _ = load_model(args.checkpoint, "cpu")
    net.eval()
    ds = StereoPairs(args.data, split=None, resolution=(W, H))
    parts = ("all", "depth edges", "elsewhere", "near third", "middle third", "far third")
    err_sum = dict.fromkeys(parts, 0.0)
    count = dict.fromkeys(parts, 0)
    per_image: dict[str, list[float]] = {
        "model": [],
        "model, view 2 replaced by view 1": [],
        "model stretched to slope 1 per image": [],
        "constant median": [],
        f"ground truth at {W // 16}x{H // 16} (one value per 16-px token)": [],
        f"ground truth at {W // 8}x{H // 8} (8-px cells)": [],
    }
    slopes: list[float] = []
    for i in range(len(ds)):
        v1, v2 = ds[i]
        with torch.no_grad():
            r1, _ = net(_batch(v1), _batch(v2))
            same, _ = net(_batch(v1), _batch(v1))  # no disparity at all: what monocular cues give
        pred = r1["pts3d"][0, ..., 2].double().numpy()
        gt = v1["depthmap"].astype(np.float64)
        mono = same["pts3d"][0, ..., 2].double().numpy()
        valid = v1["valid_mask"] & (gt > 0) & (pred > 0) & np.isfinite(pred)
        if valid.sum() < 10:
            continue
        rel = np.abs(_scaled(pred, gt, valid) - gt) / np.where(valid, gt, 1.0)
        grad = cv2.morphologyEx(gt.astype(np.float32), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
        edge = grad > 0.05 * gt
        lo, hi = np.quantile(gt[valid], [1 / 3, 2 / 3])
        masks = {
            "all": valid,
            "depth edges": valid & edge,
            "elsewhere": valid & ~edge,
            "near third": valid & (gt < lo),
            "middle third": valid & (gt >= lo) & (gt < hi),
            "far third": valid & (gt >= hi),
        }
        for name, m in masks.items():
            err_sum[name] += float(rel[m].sum())
            count[name] += int(m.sum())
        per_image["model"].append(float(rel[valid].mean()))
        ok = valid & (mono > 0) & np.isfinite(mono)
        per_image["model, view 2 replaced by view 1"].append(
            float(np.mean(np.abs(_scaled(mono, gt, ok) - gt)[ok] / gt[ok]))
        )
        lg, lp = np.log(gt[valid]), np.log(pred[valid])
        slope = float(np.polyfit(lg, lp, 1)[0]) if lg.std() > 0 else float("nan")
        slopes.append(slope)
        # The prediction's log depth stretched about its median to slope 1: is flattening a bias
        # the metric would reward undoing, or the hedge of an uncertain predictor?
        # An image whose prediction is (nearly) flat or inverted has no slope to undo: left out
        # of this figure (dividing by its slope would blow the log depths up), and counted.
        if slope >= MIN_SLOPE:
            stretched = np.exp(np.median(lp) + (lp - np.median(lp)) / slope)
            stretched *= np.median(gt[valid]) / np.median(stretched)
            per_image["model stretched to slope 1 per image"].append(
                float(np.mean(np.abs(stretched - gt[valid]) / gt[valid]))
            )
        med = np.median(gt[valid])
        per_image["constant median"].append(float(np.mean(np.abs(med - gt[valid]) / gt[valid])))
        for name, cell in zip(list(per_image)[4:], (16, 8), strict=True):
            small = cv2.resize(gt.astype(np.float32), (W // cell, H // cell), interpolation=cv2.INTER_AREA)
            up = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR).astype(np.float64)
            per_image[name].append(float(np.mean(np.abs(_scaled(up, gt, valid) - gt)[valid] / gt[valid])))
    print(f"{args.checkpoint} on {len(per_image['model'])} pairs at {W}x{H}")
    for name in parts:
        share = err_sum[name] / err_sum["all"] * 100
        print(
            f"  {name:13s} {count[name] / count['all'] * 100:5.1f} % of pixels, "
            f"mean AbsRel {err_sum[name] / max(count[name], 1):.3f}, {share:5.1f} % of the error"
        )
    flat = len(per_image["model"]) - len(per_image["model stretched to slope 1 per image"])
    for name, values in per_image.items():
        note = f" ({flat} images with a slope below {MIN_SLOPE} left out)" if "stretched" in name and flat else ""
        print(f"  per-image mean AbsRel, {name}: {np.mean(values) if values else float('nan'):.3f}{note}")
    print(f"  median over images of the slope of log predicted on log true depth: {np.nanmedian(slopes):.2f}")


if __name__ == "__main__":
    main()
