"""``view_dataset``: rows of a dataset, and a model's prediction for them, as one Rerun recording.

Rows are read through :class:`surgical3d.data.StereoPairs` at their stored size (no crop, no
augmentation, no swap), so any dataset it reads works: synthetic renders, pseudo-labels, real
imported rows. Row ``i`` (the global row number, as ``StereoPairs[i]``) is logged at time ``i``
of the ``row`` timeline; every entity is logged for every row (an eye without depth gets an
empty point cloud), so scrubbing the timeline never shows a stale value of another row.

Entities (metres; camera frames are OpenCV's x right, y down, z forward = Rerun's RDF):

- ``world``: view coordinates (Z up for synthetic rows, whose scene frame is Z up; RDF for
  pseudo and real rows, whose world is the left camera);
- ``world/{left,right}``: ``Transform3D`` = the eye's ``cam2world`` (camera → world);
- ``world/{eye}/image``: ``Pinhole`` (``image_from_camera`` = K, resolution W × H, RDF), with
  ``image/rgb`` (``Image``) and ``image/depth`` (``DepthImage``, ``meter`` = 1: metres);
- ``world/points/{eye}``: ``Points3D``, the eye's valid depth back-projected into the world,
  X = cam2world · (depth · K⁻¹ [u, v, 1]) (:func:`surgical3d.data.pointmap`), coloured by its
  image, in row-major pixel order, evenly thinned to at most ``max_points`` (:func:`subsample`);
- ``info``: a ``TextDocument`` naming the row (sample id, source, counts, prediction figures).

With a model (anything :func:`surgical3d.model.load_checkpoint` reads), each row is read again at
the model's ``resolution`` and predicted as ``surgical3d evaluate`` predicts it
(:func:`surgical3d.evaluate.predict_pair`); in ``scaled`` mode the prediction is multiplied by the
row's median scale of :func:`surgical3d.evaluate.prepare` (median ground truth / median predicted
view-1 depth over the ground-truth pixels), in ``metric`` mode it is logged as predicted:

- ``world/pred/left``: ``Transform3D`` = left ``cam2world``; ``world/pred/left/image``:
  ``Pinhole`` with the K of the prediction's crop and size, and ``image/depth`` the predicted
  view-1 depth;
- ``world/pred/points/{left,right}``: the predicted point maps of view 1 and view 2 (both in
  the left camera's frame) moved into the world, every pixel, thinned as above.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._deps import require_package
from ..errors import OptionError

log = logging.getLogger(__name__)

#: The recording's file name inside the dataset directory when no ``out`` is given.
VIEW_RRD = "view.rrd"
#: Rows logged when none are asked for: the first ones.
DEFAULT_ROWS = 8
#: At most this many points per point cloud (per eye and row).
DEFAULT_MAX_POINTS = 100_000
APPLICATION_ID = "surgical3d_view"
EYES = ("left", "right")
PRED_MODES = ("scaled", "metric")
_ROWS_RULE = "expected row numbers and ranges, e.g. 0,3,5-9"


@dataclass(frozen=True)
class ViewResult:
    """What :func:`view_dataset` wrote: the file, the rows logged (in order), the number of
    ground-truth and predicted points over all rows."""

    path: Path
    rows: list[int]
    points: int
    predicted_points: int = 0
    checkpoint: str | None = None
    median_scales: list[float] = field(default_factory=list)


def parse_rows(text: str) -> list[int]:
    """``"0,3,5-9"`` → ``[0, 3, 5, 6, 7, 8, 9]``: comma-separated row numbers and inclusive
    ranges ``a-b`` (a ≤ b), sorted, each once. OptionError naming ``--rows`` otherwise."""
    rows: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise OptionError("--rows", text, _ROWS_RULE)
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise OptionError("--rows", text, f"range {a}-{b} runs backwards")
        rows.update(range(a, b + 1))
    return sorted(rows)


def subsample(count: int, max_points: int) -> np.ndarray:
    """Indices into ``count`` items keeping at most ``max_points``, spread evenly from the first to
    the last (all of them, in order, when ``count <= max_points``)."""
    if count <= max_points:
        return np.arange(count)
    return np.rint(np.linspace(0, count - 1, max_points)).astype(np.int64)


def _check(rows: Sequence[int] | None, max_points: int, pred_mode: str) -> None:
    if rows is not None and len(rows) == 0:
        raise OptionError("--rows", list(rows), "no rows given")
    if max_points < 1:
        raise OptionError("--max-points", max_points, "must be >= 1")
    if pred_mode not in PRED_MODES:
        raise OptionError("--pred-mode", pred_mode, f"must be one of {list(PRED_MODES)}")


def _out_path(data: str | Path, out: str | Path | None) -> Path:
    if out is not None:
        return Path(out)
    if not Path(data).is_dir():
        raise OptionError("--out", None, "needed when the dataset is not a directory")
    return Path(data) / VIEW_RRD


def _points(pts: np.ndarray, rgb: np.ndarray, mask: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions (N, 3) float32, colours (N, 3) uint8) of the masked pixels, thinned."""
    flat = np.flatnonzero(mask)
    keep = flat[subsample(len(flat), max_points)]
    return pts.reshape(-1, 3)[keep], rgb.reshape(-1, 3)[keep]


def _world(pts_cam: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """Points (H, W, 3) in a camera frame → the world frame, in float64, as float32."""
    T = np.asarray(cam2world, np.float64)
    return (pts_cam.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def view_dataset(
    data: str | Path,
    out: str | Path | None = None,
    *,
    rows: Sequence[int] | None = None,
    split: str | None = None,
    max_points: int = DEFAULT_MAX_POINTS,
    model: Any = None,
    resolution: int | tuple[int, int] | None = 512,
    pred_mode: str = "scaled",
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> ViewResult:
    """Write the Rerun recording of ``rows`` (global row numbers; None = the first
    :data:`DEFAULT_ROWS`) of the dataset ``data`` (anything StereoPairs reads; ``split`` None =
    all shards) to ``out`` (default ``data/view.rrd``), with the entities of the module doc.
    ``model``: a GeometryTransformer or a checkpoint path whose prediction at ``resolution``
    (512 = DUSt3R's aspect buckets, or (W, H)) is logged beside the ground truth, median scaled
    (``pred_mode="scaled"``) or as predicted (``"metric"``). The file appears whole or not at
    all (written under a temporary name, then renamed)."""
    from ..data import StereoPairs
    from ..dataset import temp_path
    from ..evaluate import load_model

    _check(rows, max_points, pred_mode)
    path = _out_path(data, out)
    rr = require_package("rerun", "rerun-sdk", "view")
    ds = StereoPairs(data, split=split, resolution=None, swap_prob=0.0, crop="center")
    n = len(ds)
    chosen = list(range(min(n, DEFAULT_ROWS))) if rows is None else sorted({int(r) for r in rows})
    for r in chosen:
        if not 0 <= r < n:
            raise OptionError("--rows", r, f"not a row of the dataset (it has rows 0..{n - 1})")
    net, checkpoint = load_model(model, device) if model is not None else (None, None)
    ds_pred = None
    if net is not None:
        ds_pred = StereoPairs(data, split=split, resolution=resolution, swap_prob=0.0, crop="center")

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    rec = rr.RecordingStream(APPLICATION_ID)
    rec.set_log_time_enabled(False)  # one timeline, ``row``: the viewer opens on it
    rec.save(tmp)
    total = total_pred = 0
    scales: list[float] = []
    done = False
    try:
        for i in chosen:
            rec.set_time("row", sequence=i)
            views = ds[i]
            points, lines, plane = _log_truth(rr, rec, i, views, max_points)
            total += points
            if net is not None and ds_pred is not None:
                points, scale, line = _log_prediction(rr, rec, net, ds_pred[i], pred_mode, max_points, plane, device)
                total_pred += points
                scales.append(scale)
                lines += ["", line]
            rec.log("info", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))
            if progress is not None:
                progress(1, len(chosen))
        rec.flush()
        done = True
    finally:
        rec.disconnect()  # closes the file: its footer is written
        if done:
            os.replace(tmp, path)
        tmp.unlink(missing_ok=True)
    log.info("%s: %d rows, %d points, %d predicted points", path, len(chosen), total, total_pred)
    return ViewResult(path, chosen, total, total_pred, checkpoint, scales)


def _log_truth(
    rr: Any, rec: Any, i: int, views: tuple[dict, dict], max_points: int
) -> tuple[int, list[str], float | None]:
    """Log row ``i``'s ground truth: the world's axes, both eyes' cameras, images, depth and
    point clouds. Returns (points logged, the info lines, the pinholes' image-plane distance)."""
    from ..data import pointmap, rgb_u8

    source = views[0]["source"]
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP if source == "synthetic" else rr.ViewCoordinates.RDF)
    lines = [f"## row {i}: {views[0]['instance'].rsplit('/', 1)[0]}", ""]
    lines.append(f"dataset `{views[0]['dataset']}`, source `{source}`, scene `{views[0]['label']}`")
    # Frustums a quarter of the way to the left eye's median depth: the scale of the scene.
    valid_depth = views[0]["depthmap"][views[0]["valid_mask"]]
    plane = 0.25 * float(np.median(valid_depth)) if valid_depth.size else None
    total = 0
    for eye, v in zip(EYES, views):
        K, c2w = v["camera_intrinsics"].astype(np.float64), v["cam2world"].astype(np.float64)
        depth, rgb = v["depthmap"], rgb_u8(v["img"])
        h, w = depth.shape
        _log_camera(rr, rec, f"world/{eye}", K, c2w, w, h, plane)
        rec.log(f"world/{eye}/image/rgb", rr.Image(rgb))
        rec.log(f"world/{eye}/image/depth", rr.DepthImage(depth, meter=1.0))
        pos, col = _points(pointmap(depth, K, c2w), rgb, v["valid_mask"], max_points)
        rec.log(f"world/points/{eye}", rr.Points3D(pos, colors=col))
        total += len(pos)
        lines.append(f"- {eye}: {w}×{h}, {int(v['valid_mask'].sum())} depth pixels, {len(pos)} points")
    return total, lines, plane


def _log_prediction(
    rr: Any,
    rec: Any,
    net: Any,
    views: tuple[dict, dict],
    pred_mode: str,
    max_points: int,
    plane: float | None,
    device: str,
) -> tuple[int, float, str]:
    """Predict the pair ``views`` (read at the model's resolution) and log it under
    ``world/pred``. Returns (points logged, the scale applied, the info line)."""
    from ..data import rgb_u8
    from ..evaluate import depth_metrics, evaluation_mask, predict_pair

    v1, v2 = views
    pts1, pts2 = predict_pair(net, v1, v2, device)
    gt = v1["depthmap"].astype(np.float64)
    mask = evaluation_mask(gt, None, v1["valid_mask"])
    scale, figures = 1.0, "no ground truth at this size"
    if mask.any():
        scaled, median_scale = depth_metrics(pts1[..., 2], gt, mask, scaled=True)
        metric, _ = depth_metrics(pts1[..., 2], gt, mask, scaled=False)
        scale = median_scale if pred_mode == "scaled" else 1.0
        figures = (
            f"AbsRel {scaled['abs_rel']:.4f} median scaled (scale {median_scale:.4g}), {metric['abs_rel']:.4f} metric"
        )
    K, c2w = v1["camera_intrinsics"].astype(np.float64), v1["cam2world"].astype(np.float64)
    h, w = gt.shape
    _log_camera(rr, rec, "world/pred/left", K, c2w, w, h, plane)
    rec.log("world/pred/left/image/depth", rr.DepthImage((pts1[..., 2] * scale).astype(np.float32), meter=1.0))
    total = 0
    for eye, pts, v in zip(EYES, (pts1, pts2), views):
        every = np.ones(pts.shape[:2], bool)  # the model predicts every pixel
        pos, col = _points(_world(pts * np.float32(scale), c2w), rgb_u8(v["img"]), every, max_points)
        rec.log(f"world/pred/points/{eye}", rr.Points3D(pos, colors=col))
        total += len(pos)
    return total, scale, f"prediction ({pred_mode}, {w}×{h}, logged × {scale:.4g}): {figures}"


def _log_camera(
    rr: Any, rec: Any, entity: str, K: np.ndarray, cam2world: np.ndarray, w: int, h: int, plane: float | None
) -> None:
    """An eye: its pose (camera → world) at ``entity``, its pinhole at ``entity/image``."""
    rec.log(entity, rr.Transform3D(translation=cam2world[:3, 3], mat3x3=cam2world[:3, :3]))
    pinhole = {"image_plane_distance": plane} if plane is not None else {}
    rec.log(
        f"{entity}/image",
        rr.Pinhole(image_from_camera=K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF, **pinhole),
    )
