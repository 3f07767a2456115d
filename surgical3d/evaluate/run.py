"""``evaluate_dataset``: a geometry model on any dataset with depth, beside two baselines.

Every row is read through :class:`surgical3d.data.StereoPairs` at the evaluation resolution (no
augmentation, no swap) and the model predicts view 1's point map. Per row it computes the
:mod:`.metrics` of view-1 depth, metric and median scaled:

- ``all/<predictor>/<mode>/<metric>``: on every evaluated ground-truth pixel, for the model and
  the constant-median predictor (one depth everywhere: the median over rows of each row's
  ground-truth median; after median scaling it is each row's own median);
- ``sgbm/<predictor>/<mode>/<metric>``: rectified stereo rows only, on the ground-truth pixels
  where bare SGBM (:mod:`.baselines`) gives a depth, for the model, the constant and SGBM;
- ``pts_left/<predictor>/<mode>/err_m`` (and ``pts_left_sgbm/...`` on the SGBM pixels): mean
  Euclidean point-map error of view 1 in its camera frame (the constant and SGBM points lie on
  the pixel rays; scaled: the row's depth median scale); ``pts_right/model/<mode>/err_m``: the
  model's view-2 points in view 1's frame, where view 2 has depth.

Writes ``rows.csv`` (one line per row, those columns), ``summary.json`` (their means over
rows, the counts, the SGBM settings, the binned error against depth), ``error_vs_depth.png``
and ``worst_rows.png`` (the rows of largest median-scaled model AbsRel).
"""

from __future__ import annotations

import csv
import heapq
import io
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import OptionError
from .baselines import SGBM_PARAMS, constant_prediction, is_rectified_pair, sgbm_depth
from .figures import colour_depth, colour_error, error_vs_depth_plot, png_bytes, worst_rows_sheet
from .metrics import METRICS, MIN_DEPTH_M, MODES, depth_metrics, evaluation_mask, prepare
from .predict import load_model, predict_pair

log = logging.getLogger(__name__)

ROWS_CSV, SUMMARY_JSON, PLOT_PNG, WORST_PNG = "rows.csv", "summary.json", "error_vs_depth.png", "worst_rows.png"
ID_COLUMNS = ("sample_id", "dataset", "source", "scene_id", "width", "height", "pixels", "sgbm_pixels", "stereo")
#: Depth bins of the error-against-depth plot.
BINS = 12
WORST = 6
PLOT_SERIES = ("model/scaled", "model/metric", "constant_median/metric", "sgbm/metric")


def metric_columns() -> list[str]:
    """Every per-row figure, in CSV order."""
    cols = [f"all/{p}/{m}/{k}" for p in ("model", "constant_median") for m in MODES for k in METRICS]
    cols += [f"sgbm/{p}/{m}/{k}" for p in ("model", "constant_median", "sgbm") for m in MODES for k in METRICS]
    cols += [f"pts_left/{p}/{m}/err_m" for p in ("model", "constant_median") for m in MODES]
    cols += [f"pts_left_sgbm/{p}/{m}/err_m" for p in ("model", "constant_median", "sgbm") for m in MODES]
    cols += [f"pts_right/model/{m}/err_m" for m in MODES]
    return [*cols, "model/median_scale"]


def _check(depth_cap_m: float | None, max_rows: int | None) -> None:
    if depth_cap_m is not None and not (np.isfinite(depth_cap_m) and depth_cap_m > 0):
        raise OptionError("--depth-cap-m", depth_cap_m, "must be a positive number of metres")
    if max_rows is not None and max_rows < 1:
        raise OptionError("--max-rows", max_rows, "must be >= 1")


def _pts_error(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float | None:
    if not mask.any():
        return None
    return float(np.linalg.norm(pred[mask].astype(np.float64) - gt[mask].astype(np.float64), axis=-1).mean())


def evaluate_dataset(
    model: Any,
    data: str | Path | Sequence[str | Path],
    *,
    out_dir: str | Path,
    split: str | None = None,
    resolution: int | tuple[int, int] | None = 512,
    depth_cap_m: float | None = None,
    max_rows: int | None = None,
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Evaluate ``model`` (a GeometryTransformer or a checkpoint path) on ``data`` (datasets
    StereoPairs reads; ``split`` None = all shards) at ``resolution``; ``depth_cap_m`` leaves out
    ground truth beyond it and clips predictions to it; ``max_rows`` evaluates the first rows
    only. Writes the files listed in the module doc into ``out_dir``; returns the summary."""
    from ..data import StereoPairs, rgb_u8
    from ..dataset import atomic_write

    _check(depth_cap_m, max_rows)
    net, checkpoint = load_model(model, device)
    ds = StereoPairs(data, split=split, resolution=resolution, swap_prob=0.0, crop="center")
    n = len(ds) if max_rows is None else min(len(ds), max_rows)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    # Pass 1 (ground truth only): the constant's depth and the range of the depth bins.
    medians, lo, hi = [], np.inf, 0.0
    for i in range(n):
        v1, _ = ds[i]
        gt = v1["depthmap"]
        m = evaluation_mask(gt, depth_cap_m, v1["valid_mask"])
        if m.any():
            medians.append(float(np.median(gt[m].astype(np.float64))))
            lo, hi = min(lo, float(gt[m].min())), max(hi, float(gt[m].max()))
    constant = float(np.median(medians)) if medians else float("nan")
    edges = np.linspace(lo, hi if hi > lo else lo + 1e-6, BINS + 1) if medians else np.zeros(BINS + 1)
    bin_sum = {s: np.zeros(BINS) for s in PLOT_SERIES}
    bin_count = {s: np.zeros(BINS, np.int64) for s in PLOT_SERIES}

    columns = metric_columns()
    records: list[dict[str, Any]] = []
    worst: list[tuple[float, int, list[np.ndarray], str]] = []
    skipped = 0
    for i in range(n):
        v1, v2 = ds[i]
        gt = v1["depthmap"].astype(np.float64)
        mask = evaluation_mask(gt, depth_cap_m, v1["valid_mask"])
        if not mask.any():
            skipped += 1
            continue
        pts1, pts2 = predict_pair(net, v1, v2, device)
        pred = pts1[..., 2].astype(np.float64)
        rec: dict[str, Any] = dict.fromkeys(columns)
        K1, K2 = v1["camera_intrinsics"].astype(np.float64), v2["camera_intrinsics"].astype(np.float64)
        T12 = v2["camera_pose"].astype(np.float64)
        stereo = is_rectified_pair(K1, K2, T12)
        sgbm = sgbm_depth(rgb_u8(v1["img"]), rgb_u8(v2["img"]), K1, K2, float(T12[0, 3])) if stereo else None
        mask_s = mask & (sgbm > 0) if sgbm is not None else np.zeros_like(mask)
        rec.update(
            sample_id=v1["instance"].rsplit("/", 1)[0],
            dataset=v1["dataset"],
            source=v1["source"],
            scene_id=v1["label"],
            width=int(gt.shape[1]),
            height=int(gt.shape[0]),
            pixels=int(mask.sum()),
            sgbm_pixels=int(mask_s.sum()),
            stereo=stereo,
        )
        const = constant_prediction(gt.shape, constant)
        preds: dict[str, Any] = {"model": pred, "constant_median": const, "sgbm": sgbm}  # sgbm: None off stereo
        scales: dict[tuple[str, str], float] = {}
        for pixels, m, names in (("all", mask, ("model", "constant_median")), ("sgbm", mask_s, tuple(preds))):
            if not m.any():
                continue
            for name in names:
                for mode in MODES:
                    errs, scale = depth_metrics(preds[name], gt, m, scaled=mode == "scaled", depth_cap_m=depth_cap_m)
                    scales[(pixels, name)] = scale if mode == "scaled" else scales.get((pixels, name), 1.0)
                    rec.update({f"{pixels}/{name}/{mode}/{k}": v for k, v in errs.items()})
        rec["model/median_scale"] = scales[("all", "model")]
        # Point maps of view 1 (and the model's view 2, where it has depth).
        gt_pts = v1["pts3d"].astype(np.float64)
        for pixels, m, names in (
            ("pts_left", mask, ("model", "constant_median")),
            ("pts_left_sgbm", mask_s, tuple(preds)),
        ):
            if not m.any():
                continue
            for name in names:
                for mode in MODES:
                    if name == "model":
                        s = scales[("all" if pixels == "pts_left" else "sgbm", "model")] if mode == "scaled" else 1.0
                        p = pts1.astype(np.float64) * s
                    else:
                        z, _, s = prepare(preds[name], gt, m, scaled=mode == "scaled", depth_cap_m=depth_cap_m)
                        p = np.zeros_like(gt_pts)
                        p[m] = gt_pts[m] * (z / gt[m])[:, None]  # the point on the pixel's ray at depth z
                    rec[f"{pixels}/{name}/{mode}/err_m"] = _pts_error(p, gt_pts, m)
        m2 = evaluation_mask(v2["depthmap"], depth_cap_m, v2["valid_mask"])
        for mode in MODES:
            s = rec["model/median_scale"] if mode == "scaled" else 1.0
            rec[f"pts_right/model/{mode}/err_m"] = _pts_error(pts2 * s, v2["pts3d"], m2)
        # Error against depth, and the worst rows.
        b = np.asarray(np.clip(np.searchsorted(edges, gt, side="right") - 1, 0, BINS - 1), np.int64)
        for series in PLOT_SERIES:
            name, mode = series.split("/")
            m = mask_s if name == "sgbm" else mask
            if preds[name] is None or not m.any():
                continue
            p, g, _ = prepare(preds[name], gt, m, scaled=mode == "scaled", depth_cap_m=depth_cap_m)
            np.add.at(bin_sum[series], b[m], np.abs(p - g) / g)
            np.add.at(bin_count[series], b[m], 1)
        key = rec["all/model/scaled/abs_rel"]
        if len(worst) < WORST or key > worst[0][0]:
            p_full = np.maximum(np.where(np.isfinite(pred), pred, MIN_DEPTH_M), MIN_DEPTH_M) * rec["model/median_scale"]
            if depth_cap_m is not None:
                p_full = np.minimum(p_full, depth_cap_m)
            err = np.zeros_like(gt)
            err[mask] = np.abs(p_full[mask] - gt[mask]) / gt[mask]
            glo, ghi = float(gt[mask].min()), float(gt[mask].max())
            tiles = [
                rgb_u8(v1["img"]),
                colour_depth(gt, glo, ghi),
                colour_depth(p_full, glo, ghi),
                colour_error(err, mask),
            ]
            item = (float(key), i, tiles, f"{rec['sample_id']} AbsRel {key:.3f}")
            (heapq.heappush if len(worst) < WORST else heapq.heapreplace)(worst, item)
        records.append(rec)
        if progress is not None:
            progress(1, n)

    summary = _summary(records, columns, skipped, constant, edges, bin_sum, bin_count)
    summary.update(
        data=[str(p) for p in ([data] if isinstance(data, str | Path) else data)],
        split=split,
        resolution=resolution if not isinstance(resolution, tuple) else list(resolution),
        depth_cap_m=depth_cap_m,
        max_rows=max_rows,
        checkpoint=checkpoint,
        model=getattr(getattr(net, "config", None), "arch", type(net).__name__),
    )
    atomic_write(out / ROWS_CSV, _csv(records, columns))
    atomic_write(out / SUMMARY_JSON, json.dumps(summary, indent=2, allow_nan=False))
    atomic_write(
        out / PLOT_PNG,
        png_bytes(error_vs_depth_plot(summary["error_vs_depth"]["bin_edges_m"], summary["error_vs_depth"]["abs_rel"])),
    )
    if worst:
        ranked = sorted(worst, key=lambda t: (-t[0], t[1]))
        atomic_write(out / WORST_PNG, png_bytes(worst_rows_sheet([t[2] for t in ranked], [t[3] for t in ranked])))
    return summary


def _mean(values: list[Any]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _summary(records, columns, skipped, constant, edges, bin_sum, bin_count) -> dict[str, Any]:
    stereo = [r for r in records if r["stereo"]]
    return {
        "rows": len(records),
        "rows_without_ground_truth": skipped,
        "stereo_rows": len(stereo),
        "sgbm_rows": sum(1 for r in records if r["sgbm_pixels"]),
        "pixels": sum(r["pixels"] for r in records),
        "sgbm_pixels": sum(r["sgbm_pixels"] for r in records),
        "sgbm_coverage": (sum(r["sgbm_pixels"] for r in stereo) / sum(r["pixels"] for r in stereo) if stereo else None),
        "aggregation": "each figure is the mean over rows of the per-row value (rows where it is defined)",
        "min_depth_m": MIN_DEPTH_M,
        "constant_median_m": None if not np.isfinite(constant) else constant,
        "constant_median": "one depth everywhere: the median over rows of each row's ground-truth median",
        "metrics": {c: _mean([r[c] for r in records]) for c in columns},
        "rows_counted": {c: sum(1 for r in records if r[c] is not None) for c in columns},
        "sgbm": SGBM_PARAMS,
        "error_vs_depth": {
            "bin_edges_m": [float(e) for e in edges],
            "abs_rel": {
                s: [float(bin_sum[s][k] / bin_count[s][k]) if bin_count[s][k] else None for k in range(BINS)]
                for s in PLOT_SERIES
            },
            "pixels": {s: bin_count[s].tolist() for s in PLOT_SERIES},
        },
        "files": {"rows": ROWS_CSV, "plot": PLOT_PNG, "worst_rows": WORST_PNG},
    }


def _csv(records: list[dict[str, Any]], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*ID_COLUMNS, *columns])
    for r in records:
        w.writerow([*(r[c] for c in ID_COLUMNS), *("" if r[c] is None else repr(float(r[c])) for c in columns)])
    return buf.getvalue()
