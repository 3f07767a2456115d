"""``pseudolabel_dataset``: real stereo recordings → rectified, confidence-filtered shard rows.

Per recording: check it (frame counts, layout, calibration), rectify, sample frames, skip
blurry and near-duplicate ones, label each pair, keep the pixels that pass the confidence,
depth-range and mask filters, and drop a frame with too few of them. Rows follow schema v1
with ``source = "pseudo"``; the left depth holds only kept pixels, the left confidence the
full map (so a stricter filter needs no relabelling) and ``params`` the threshold used.

Work is resumable per recording: each finished recording's shards wait under ``DIR/.parts``
and are listed in ``DIR/.surgical3d-pseudolabel.json``; a rerun with the same options labels
only the rest. Once every recording is done (or skipped as bad), the shards are linked into
``DIR/data/{split}-{i:05d}-of-{n:05d}.parquet`` and the manifest, card and preview written.

One run at a time holds ``DIR/.surgical3d-pseudolabel.lock``; a second one refuses at once.
Finalising never removes or replaces a shard the manifest on disk lists before the new manifest
is in place (or, when a listed name must take other bytes, that manifest is withdrawn first), so
a killed run leaves a directory whose manifest, if any, is true, and a rerun completes it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..dataset import (
    CARD,
    CONFIDENCE_SCALE,
    DATA_DIR,
    DEFAULT_DEPTH_SCALE,
    MANIFEST,
    PARTS_DIR,
    PREVIEW,
    PSEUDO_LOCK_FILE,
    PSEUDO_STATE_FILE,
    DirLock,
    Encoding,
    EyeData,
    atomic_write,
    build_manifest,
    build_row,
    max_depth_m,
    remove_dataset_files,
    remove_stale_temporaries,
    sha256_file,
    shard_name,
    temp_path,
    write_card,
    write_manifest,
    write_preview,
    write_shard,
)
from ..errors import DatasetError, OptionError, VideoError, check_policy
from . import labelers
from .calibration import (
    UNITS,
    CalibrationError,
    StereoCalibration,
    find_calibration,
    load_calibration,
    rectified_calibration,
)
from .discover import discover_sources
from .frames import (
    MASKS,
    OpenedSource,
    StereoSource,
    canonical_layout,
    exclusion_mask,
    open_source,
    sample_indices,
    sharpness,
    thumbnail,
)
from .rectify import Rectification, rectify_calibration

log = logging.getLogger(__name__)

DEPTH_SCALE = DEFAULT_DEPTH_SCALE
#: What ``--overwrite`` removes from a pseudo-label directory.
PSEUDO_FILES = (PSEUDO_STATE_FILE, MANIFEST, CARD, PREVIEW, PARTS_DIR, DATA_DIR)
#: Held for a whole run: two runs on one directory would delete each other's part shards.
#: (Its name belongs in dataset/layout.py beside LOCK_FILE; defined here until it moves.)
#: A run touches its lock at least this often (DirLock breaks locks untouched for stale_s).
LOCK_REFRESH_S = 60.0


def part_name(key: str, number: int) -> str:
    """The file name of a recording's ``number``-th part shard under ``DIR/.parts``."""
    return f"{key}-{number:05d}.parquet"


def own_parts(parts_dir: Path, key: str) -> list[Path]:
    """The part shards of recording ``key``, and only those: keys may extend one another
    (folders ``x`` and ``x-left`` give keys ``x-left`` and ``x-left-left``), so a glob
    ``{key}-*`` would take another recording's parts."""
    pattern = re.compile(re.escape(key) + r"-\d{5,}\.parquet")
    return sorted(p for p in parts_dir.glob("*.parquet") if pattern.fullmatch(p.name))


@dataclass(frozen=True)
class PseudolabelOptions:
    """Everything that shapes the output (its text is the dataset's ``recipe``)."""

    labeler: str = "sgbm"  # a registered labeler name (labelers.names())
    checkpoint: str | None = None  # geometry labeler weights
    device: str = "auto"  # model labelers: auto | cpu | cuda[:i]
    labeler_options: dict[str, Any] = field(default_factory=dict)  # extra keyword options of the labeler
    layout: str | None = None  # None: detect; stacked | side-by-side | interlaced | separate | pairs
    calibration: str | None = None  # one file for every recording; None: find one beside each
    calibration_units: str = "auto"  # unit of T in calibration files: auto | mm | m
    assume_rectified: bool = False  # frames are rectified: use fx (fy, cx, cy) and baseline_m
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    baseline_m: float | None = None
    every: int = 1  # take every N-th frame ...
    per_second: float | None = None  # ... or this many frames per second of video
    start: int = 0  # first frame index
    max_frames: int | None = None  # candidate frames per recording
    min_sharpness: float = 5.0  # skip frames whose variance of Laplacian is lower (0: keep all)
    max_duplicate_diff: float = 0.5  # skip frames whose thumbnail differs less (grey levels) from the last one
    masks: tuple[str, ...] = ("specular",)  # pixels to drop: specular, instruments
    min_confidence: float = 0.5  # keep pixels with confidence >= this ...
    confidence_quantile: float | None = None  # ... and >= this per-frame quantile of the matched pixels
    min_depth_m: float = 0.02
    max_depth_m: float = 0.25
    min_valid_fraction: float = 0.3  # drop a frame keeping fewer pixels than this fraction
    frames_per_shard: int = 64
    split: str = "train"
    image_format: str = "png"  # png | jpeg for the RGB images

    def validate(self) -> None:
        """Raise OptionError naming the command-line option of the first bad value."""
        labelers.get(self.labeler)
        canonical_layout(self.layout)
        checks = [
            (
                "--calibration-units",
                self.calibration_units,
                self.calibration_units in UNITS,
                f"must be one of {list(UNITS)}",
            ),
            ("--every", self.every, self.every >= 1, "must be >= 1"),
            ("--per-second", self.per_second, self.per_second is None or self.per_second > 0, "must be > 0"),
            ("--start", self.start, self.start >= 0, "must be >= 0"),
            ("--max-frames", self.max_frames, self.max_frames is None or self.max_frames >= 1, "must be >= 1"),
            ("--min-confidence", self.min_confidence, 0 <= self.min_confidence <= 1, "must be in [0, 1]"),
            (
                "--confidence-quantile",
                self.confidence_quantile,
                self.confidence_quantile is None or 0 <= self.confidence_quantile < 1,
                "must be in [0, 1)",
            ),
            (
                "--depth-range-m",
                [self.min_depth_m, self.max_depth_m],
                0 < self.min_depth_m < self.max_depth_m <= max_depth_m(DEPTH_SCALE),
                f"needs 0 < min < max <= {max_depth_m(DEPTH_SCALE):.3f} m",
            ),
            ("--min-valid-fraction", self.min_valid_fraction, 0 <= self.min_valid_fraction <= 1, "must be in [0, 1]"),
            ("--frames-per-shard", self.frames_per_shard, self.frames_per_shard >= 1, "must be >= 1"),
            ("--split", self.split, self.split.isidentifier(), "must be an identifier"),
            ("--image-format", self.image_format, self.image_format in ("png", "jpeg"), "must be png or jpeg"),
        ]
        for key, value, ok, rule in checks:
            if not ok:
                raise OptionError(key, value, rule)
        for m in self.masks:
            if m not in MASKS:
                raise OptionError("--mask", m, f"unknown mask (known: {', '.join(MASKS)})")
        if self.assume_rectified and (self.fx is None or self.baseline_m is None):
            raise OptionError("--assume-rectified", True, "needs --fx and --baseline-m")

    def text(self) -> str:
        """``key = value`` lines (JSON values), sorted: the dataset's recipe text."""
        d = dataclasses.asdict(self)
        d["masks"] = list(self.masks)
        return "".join(f"{k} = {json.dumps(v, sort_keys=True)}\n" for k, v in sorted(d.items()))


# --------------------------------------------------------------------------------------------
# One frame


def filter_label(
    depth_m: np.ndarray, confidence: np.ndarray, exclude: np.ndarray | None, opts: PseudolabelOptions
) -> tuple[np.ndarray, float]:
    """Pixels to keep: (H, W) bool, and the absolute confidence threshold used (the larger of
    ``min_confidence`` and the per-frame ``confidence_quantile`` of the matched pixels)."""
    thr = opts.min_confidence
    matched = (depth_m > 0) & (confidence > 0)
    if opts.confidence_quantile is not None and matched.any():
        thr = max(thr, float(np.quantile(confidence[matched], opts.confidence_quantile)))
    keep = matched & (confidence >= thr) & (depth_m >= opts.min_depth_m) & (depth_m <= opts.max_depth_m)
    if exclude is not None:
        keep &= ~exclude
    return keep, thr


def label_frame(
    left: np.ndarray, right: np.ndarray, rect: Rectification, labeler: labelers.Labeler, opts: PseudolabelOptions
) -> tuple[labelers.StereoLabel, np.ndarray, float, np.ndarray]:
    """Rectified pair → (label, keep mask (H, W) bool, threshold, exclusion mask (H, W) bool)."""
    lab = labeler.label(left, right, rect.K_left, rect.K_right, rect.baseline_m)
    if lab.depth_m.shape != left.shape[:2] or lab.confidence.shape != left.shape[:2]:
        raise ValueError(f"labeler {labeler.name} returned {lab.depth_m.shape} depth for a {left.shape} image")
    exclude = exclusion_mask(left, opts.masks, outside=True)
    keep, thr = filter_label(lab.depth_m, lab.confidence, exclude, opts)
    return lab, keep, thr, exclude


_ENCODER: list[ThreadPoolExecutor] = []


def _encoder() -> ThreadPoolExecutor:
    # PNG encoding is a third of a frame's time at 1280x1024; cv2.imencode releases the GIL.
    if not _ENCODER:
        _ENCODER.append(ThreadPoolExecutor(max_workers=4, thread_name_prefix="surgical3d-encode"))
    return _ENCODER[0]


def make_row(
    key: str,
    relpath: str,
    index: int,
    left: np.ndarray,
    right: np.ndarray,
    depth_m: np.ndarray,
    confidence: np.ndarray,
    rect: Rectification,
    identity: str,
    params: dict[str, Any],
    options_sha: str,
    image_format: str,
) -> dict[str, Any]:
    """One schema-v1 row of a pseudo-labelled pair (world = this frame's rectified left camera)."""
    right_c2w = np.eye(4)
    right_c2w[0, 3] = rect.baseline_m
    return build_row(
        sample_id=f"{key}-{index:08d}",
        source="pseudo",
        scene_id=key,
        frame_index=int(index),
        left=EyeData(left, rect.K_left, np.eye(4), depth_m=depth_m, confidence=confidence),
        right=EyeData(right, rect.K_right, right_c2w),
        baseline_m=float(rect.baseline_m),
        params=params,
        seed=0,
        recipe_sha256=options_sha,
        labeler=identity,
        source_video=relpath,
        encoding=Encoding(image_format=image_format, depth_scale=DEPTH_SCALE),
        pool=_encoder(),
    )


# --------------------------------------------------------------------------------------------
# The run


class _Run:
    """The output directory's state: options, finished recordings and their part shards."""

    def __init__(self, out: Path, options_sha: str, options_text: str, overwrite: bool):
        self.out, self.sha = out, options_sha
        self.state_path = out / PSEUDO_STATE_FILE
        self.parts = out / PARTS_DIR
        if overwrite:
            _refuse_other_source(out)
            remove_dataset_files(out, PSEUDO_FILES)
        man = out / MANIFEST
        if man.exists():
            try:
                source = json.loads(man.read_text()).get("source")
            except (OSError, json.JSONDecodeError) as err:
                raise DatasetError(man, f"unreadable ({err}); use --overwrite to start again") from err
            if source != "pseudo":
                raise DatasetError(out, f"holds a {source} dataset; use another --out")
        if self.state_path.exists():
            try:
                self.state = json.loads(self.state_path.read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise DatasetError(self.state_path, f"unreadable ({err}); use --overwrite to start again") from err
            if self.state.get("options_sha256") != options_sha:
                raise DatasetError(
                    out,
                    f"holds pseudo-labels made with other options (sha256 "
                    f"{str(self.state.get('options_sha256'))[:12]}…, these {options_sha[:12]}…); "
                    f"use --overwrite or another --out",
                )
        else:
            if any((out / DATA_DIR).glob("*.parquet")):
                raise DatasetError(
                    out, "holds shards of an unknown dataset (no surgical3d manifest or state file); use another --out"
                )
            if not man.exists():
                for name in (CARD, PREVIEW):
                    if (out / name).exists():
                        raise DatasetError(out / name, "is not part of a surgical3d dataset here; use another --out")
            self.state = {"options_sha256": options_sha, "options": options_text, "done": {}}
        self.parts.mkdir(parents=True, exist_ok=True)
        # The run lock is held: every temporary left here is a dead run's.
        for tmp in self.parts.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
        if (out / DATA_DIR).is_dir():
            remove_stale_temporaries(out / DATA_DIR)
        for key, rec in list(self.done.items()):
            lost = [e["part"] for e in rec.get("parts", []) if not (self.parts / e["part"]).is_file()]
            if lost:
                log.warning("%s: part shard %s is missing; labelling %s again", out, lost[0], rec.get("relpath", key))
                del self.done[key]

    @property
    def done(self) -> dict[str, Any]:
        return self.state["done"]

    def finish(self, key: str, record: dict[str, Any]) -> None:
        self.done[key] = record
        atomic_write(self.state_path, json.dumps(self.state, indent=1))


def _refuse_other_source(out: Path) -> None:
    """``--overwrite`` replaces pseudo-labels only: refuse a directory with another kind of dataset."""
    try:
        source = json.loads((out / MANIFEST).read_text()).get("source", "pseudo")
    except (OSError, ValueError, AttributeError):
        return  # no manifest, or an unreadable one: what --overwrite is for
    if source != "pseudo":
        raise DatasetError(out, f"holds a {source} dataset; --overwrite replaces only pseudo-labels: use another --out")


@contextmanager
def _run_lock(out: Path) -> Iterator[Callable[..., None]]:
    """Hold ``out``'s run lock for the whole run, refusing at once if another run holds it;
    yields ``refresh(force=False)``, which touches the lock (unforced: at most every LOCK_REFRESH_S)."""
    lock = DirLock(out / PSEUDO_LOCK_FILE, timeout_s=0)
    try:
        lock.__enter__()
    except DatasetError as err:
        raise DatasetError(
            out, f"another pseudolabel run holds {PSEUDO_LOCK_FILE}; wait for it to finish or use another --out"
        ) from err
    last = [time.monotonic()]

    def refresh(force: bool = False) -> None:
        if force or time.monotonic() - last[0] >= LOCK_REFRESH_S:
            lock.refresh()
            last[0] = time.monotonic()

    try:
        yield refresh
    finally:
        lock.__exit__(None, None, None)


def _calibration_for(opened: OpenedSource, root: Path, opts: PseudolabelOptions) -> StereoCalibration:
    W, H = opened.size
    if opts.assume_rectified:
        if opts.fx is None or opts.baseline_m is None:  # validate() refuses this
            raise OptionError("--assume-rectified", True, "needs --fx and --baseline-m")
        cx = (W - 1) / 2 if opts.cx is None else opts.cx
        cy = (H - 1) / 2 if opts.cy is None else opts.cy
        return rectified_calibration(opts.fx, opts.baseline_m, cx, cy, opts.fy, image_size=None)
    if opts.calibration is not None:
        return load_calibration(opts.calibration, opts.calibration_units, opts.baseline_m)
    calib = find_calibration(opened.source.path, root, opts.calibration_units, opts.baseline_m)
    if calib is None:
        raise CalibrationError(
            opened.source.path,
            "no calibration found beside it or in its parent folders; pass "
            "--calibration FILE, or --assume-rectified --fx F --baseline-m B",
        )
    return calib


def _build_labeler(opts: PseudolabelOptions) -> labelers.Labeler:
    cls = labelers.get(opts.labeler)
    kwargs = dict(opts.labeler_options)
    accepted = inspect.signature(cls.__init__).parameters
    for name, value in (
        ("min_depth_m", opts.min_depth_m),
        ("max_depth_m", opts.max_depth_m),
        ("checkpoint", opts.checkpoint),
        ("device", opts.device),
    ):
        if name in accepted and name not in kwargs and (value is not None or name != "checkpoint"):
            kwargs[name] = value
    if opts.checkpoint is not None and "checkpoint" not in accepted:
        raise OptionError("--checkpoint", opts.checkpoint, f"the {opts.labeler} labeler takes no checkpoint")
    return labelers.create(opts.labeler, **kwargs)


def pseudolabel_dataset(
    inputs: str | Path | list[str | Path],
    out: str | Path,
    *,
    options: PseudolabelOptions | None = None,
    on_bad_files: str = "error",
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    labeler_instance: labelers.Labeler | None = None,
    **fields: Any,
) -> dict[str, Any]:
    """Pseudo-label every recording under ``inputs`` into the dataset directory ``out``.

    The options are ``options`` (a :class:`PseudolabelOptions`, as the CLI builds it) or its
    fields as keyword arguments (``labeler="sgbm"``, ``every=2``, ``masks=("specular",)`` …;
    ``masks`` may hold ``"none"``: no mask). ``on_bad_files`` (:data:`BAD_FILE_POLICIES`):
    'error' stops at the first unreadable, truncated, mismatched or uncalibrated recording with
    its error; 'warn' logs it, counts it and goes on; 'skip' counts it and goes on quietly.
    ``labeler_instance`` replaces the named labeler by a ready one (tests, notebooks).
    ``progress(n, total)`` is called with n = 0 once the recordings are checked (total =
    candidate frames still to label) and with n = 1 after each candidate frame.

    Returns {recordings, labelled, resumed, skipped, skipped_inputs, frames, rows, new_rows,
    dropped, finalized}. Raises Surgical3DError subclasses for user errors (OptionError for
    options, DatasetError for the directories, also when another run holds ``out``'s run lock,
    VideoError / CalibrationError for recordings).
    """
    out = Path(out)
    check_policy(on_bad_files)
    if options is not None and fields:
        raise TypeError(f"pass options or option fields, not both (got {sorted(fields)})")
    if options is None:
        unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(PseudolabelOptions)})
        if unknown:
            raise TypeError(f"unknown pseudolabel options {unknown}")
        for name in ("calibration", "checkpoint"):
            if fields.get(name) is not None:
                fields[name] = str(fields[name])
        if "masks" in fields:
            fields["masks"] = tuple(fields["masks"])
        options = PseudolabelOptions(**fields)
    opts = dataclasses.replace(options, masks=tuple(m for m in options.masks if m != "none"))
    opts.validate()
    layout = canonical_layout(opts.layout)
    sources, root = discover_sources(inputs)
    lab = labeler_instance if labeler_instance is not None else _build_labeler(opts)
    text = opts.text() + f"labeler_identity = {json.dumps(lab.identity)}\n"
    options_sha = hashlib.sha256(text.encode()).hexdigest()
    out.mkdir(parents=True, exist_ok=True)
    with _run_lock(out) as refresh:
        return _run(
            out, sources, root, lab, opts, layout, text, options_sha, on_bad_files, overwrite, progress, refresh
        )


def _run(
    out: Path,
    sources: list[StereoSource],
    root: Path,
    lab: labelers.Labeler,
    opts: PseudolabelOptions,
    layout: str | None,
    text: str,
    options_sha: str,
    on_bad_files: str,
    overwrite: bool,
    progress: Callable[[int, int], None] | None,
    refresh: Callable[..., None],
) -> dict[str, Any]:
    """The body of :func:`pseudolabel_dataset`, run under the directory's run lock."""
    run = _Run(out, options_sha, text, overwrite)

    skipped: list[dict[str, str]] = []

    def bad(src_rel: str, err: Exception) -> None:
        if on_bad_files == "error":
            raise err
        (log.warning if on_bad_files == "warn" else log.debug)("skipping %s: %s", src_rel, err)
        skipped.append({"path": src_rel, "reason": str(err)})

    resumed = [s for s in sources if s.key in run.done]
    if resumed:
        log.info("resuming: %d of %d recordings already labelled", len(resumed), len(sources))
    plans: list[tuple[OpenedSource, StereoCalibration, Rectification, list[int]]] = []
    for src in sources:
        if src.key in run.done:
            continue
        try:
            opened = open_source(src, layout if src.kind == "video" else None)
            calib = _calibration_for(opened, root, opts)
            rect = rectify_calibration(calib, opened.size)
            idx = sample_indices(
                opened.count,
                opened.fps,
                every=opts.every,
                per_second=opts.per_second,
                start=opts.start,
                max_frames=opts.max_frames,
                path=src.path,
            )
        except (VideoError, CalibrationError) as err:
            bad(src.relpath, err)
            continue
        log.info(
            "%s: %s, %d frames, %dx%d per eye, %d candidates",
            src.relpath,
            opened.layout,
            opened.count,
            *opened.size,
            len(idx),
        )
        plans.append((opened, calib, rect, idx))
    total = sum(len(p[3]) for p in plans)
    if progress:
        progress(0, total)
    dropped = {"blurry": 0, "duplicate": 0, "few_valid_pixels": 0}
    rows_written, labelled = 0, 0
    for opened, calib, rect, idx in plans:
        refresh(force=True)
        try:
            record = _label_recording(opened, calib, rect, idx, lab, opts, run, options_sha, progress, total, refresh)
        except VideoError as err:
            for p in own_parts(run.parts, opened.source.key):
                p.unlink()
            bad(opened.source.relpath, err)
            continue
        for k in dropped:
            dropped[k] += record["stats"][k]
        rows_written += record["stats"]["rows"]
        labelled += 1
        run.finish(opened.source.key, record)
    refresh(force=True)
    manifest = finalize(out, run, skipped, opts)
    return {
        "recordings": len(sources),
        "labelled": labelled,
        "resumed": len(resumed),
        "skipped": len(skipped),
        "skipped_inputs": skipped,
        "frames": total,
        "rows": manifest["num_rows"],
        "new_rows": rows_written,
        "dropped": dropped,
        "finalized": True,
    }


def _label_recording(
    opened: OpenedSource,
    calib: StereoCalibration,
    rect: Rectification,
    idx: list[int],
    lab: labelers.Labeler,
    opts: PseudolabelOptions,
    run: _Run,
    options_sha: str,
    progress: Callable[[int, int], None] | None,
    total: int,
    refresh: Callable[..., None] = lambda **_: None,
) -> dict[str, Any]:
    src = opened.source
    for p in own_parts(run.parts, src.key):
        p.unlink()  # an interrupted earlier attempt
    stats = {"candidates": len(idx), "blurry": 0, "duplicate": 0, "few_valid_pixels": 0, "rows": 0}
    parts: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    last: np.ndarray | None = None
    cal = calib.summary()
    cal["rectified_R_left"] = rect.R_left.ravel().tolist()
    labeler_params = lab.params()

    def flush() -> None:
        if rows:
            path = run.parts / part_name(src.key, len(parts))
            entry = write_shard(rows, path)
            entry["part"] = path.name
            parts.append(entry)
            rows.clear()

    for i, left_raw, right_raw in opened.frames(idx):
        refresh()
        if progress:
            progress(1, total)
        sharp = sharpness(left_raw)
        if sharp < opts.min_sharpness:
            stats["blurry"] += 1
            continue
        thumb = thumbnail(left_raw)
        if (
            last is not None
            and opts.max_duplicate_diff > 0
            and float(np.abs(thumb - last).mean()) < opts.max_duplicate_diff
        ):
            stats["duplicate"] += 1
            continue
        last = thumb
        left, right = rect.apply(left_raw, right_raw)
        label, keep, thr, exclude = label_frame(left, right, rect, lab, opts)
        kept = float(keep.mean())
        if kept < opts.min_valid_fraction:
            stats["few_valid_pixels"] += 1
            log.debug(
                "%s frame %d: keeps %.1f%% of pixels (< %.1f%%); dropped",
                src.relpath,
                i,
                100 * kept,
                100 * opts.min_valid_fraction,
            )
            continue
        params = {
            "frame_index": i,
            "time_s": i / opened.fps if opened.fps else None,
            "layout": opened.layout,
            "sharpness": sharp,
            "kept_fraction": kept,
            "masked_fraction": float(exclude.mean()),
            "threshold": thr,
            "filter": {
                "min_confidence": opts.min_confidence,
                "confidence_quantile": opts.confidence_quantile,
                "depth_range_m": [opts.min_depth_m, opts.max_depth_m],
                "masks": list(opts.masks),
                "min_valid_fraction": opts.min_valid_fraction,
            },
            "labeler": {"name": lab.name, "identity": lab.identity, "params": labeler_params, "stats": label.stats},
            "calibration": cal,
        }
        depth = np.where(keep, label.depth_m, 0).astype(np.float32)
        rows.append(
            make_row(
                src.key,
                src.relpath,
                i,
                left,
                right,
                depth,
                label.confidence,
                rect,
                lab.identity,
                params,
                options_sha,
                opts.image_format,
            )
        )
        stats["rows"] += 1
        if len(rows) >= opts.frames_per_shard:
            flush()
    flush()
    log.info(
        "%s: %d candidates, %d blurry, %d duplicates, %d with too few valid pixels, %d rows",
        src.relpath,
        stats["candidates"],
        stats["blurry"],
        stats["duplicate"],
        stats["few_valid_pixels"],
        stats["rows"],
    )
    return {
        "relpath": src.relpath,
        "kind": src.kind,
        "layout": opened.layout,
        "frames": opened.count,
        "size": list(opened.size),
        "calibration": calib.source,
        "baseline_m": rect.baseline_m,
        "parts": parts,
        "stats": stats,
    }


# --------------------------------------------------------------------------------------------
# Finalising


def finalize(out: Path, run: _Run, skipped: list[dict[str, str]], opts: PseudolabelOptions) -> dict[str, Any]:
    """Link the finished parts into ``data/`` under their final names; write manifest, card, preview.

    Crash-safe: shards the new set needs are added (each linked to a temporary, then renamed)
    while the old manifest stays true; the new manifest follows; only then do the shards it no
    longer lists go, and the preview (which reads ``data/``) and card are written. Should a name
    the old manifest lists have to take other bytes, that manifest is withdrawn first.
    """
    data = out / DATA_DIR
    data.mkdir(exist_ok=True)
    parts = [(key, e) for key in sorted(run.done) for e in run.done[key]["parts"]]
    n = len(parts)
    listed = _listed_names(out)
    entries, names = [], set()
    for j, (key, e) in enumerate(parts):
        name = shard_name(opts.split, j, n)
        src, dst = run.parts / e["part"], data / name
        if not _holds(dst, src, e):
            if name in listed and (out / MANIFEST).exists():
                log.info("%s: data/%s takes other bytes; withdrawing the old manifest first", out, name)
                (out / MANIFEST).unlink()
            _place(src, dst)
        names.add(name)
        entries.append(
            {
                "file": f"data/{name}",
                "split": opts.split,
                "rows": e["rows"],
                "bytes": e["bytes"],
                "sha256": e["sha256"],
                "source_video": run.done[key]["relpath"],
            }
        )
    sizes = [tuple(r["size"]) for r in run.done.values() if r["stats"]["rows"]]
    W, H = max(set(sizes), key=sizes.count) if sizes else (0, 0)
    manifest = build_manifest(
        source="pseudo",
        recipe_sha256=run.sha,
        recipe=run.state["options"],
        entries=entries,
        width=W,
        height=H,
        depth_scale=DEPTH_SCALE,
        confidence_scale=CONFIDENCE_SCALE,
        instances={},
        extra={
            "recordings": {k: {kk: v for kk, v in r.items() if kk != "parts"} for k, r in sorted(run.done.items())},
            "skipped_inputs": skipped,
        },
    )
    num_rows = manifest["num_rows"]
    write_manifest(out, manifest)
    _remove_unlisted(data, names)
    if num_rows:
        write_preview(out)
    write_card(out, manifest)
    if not num_rows:
        log.warning("%s: no frame kept; lower --min-confidence or --min-valid-fraction", out)
    return manifest


def _listed_names(out: Path) -> set[str]:
    """File names in ``data/`` that the manifest on disk lists (none without a readable one)."""
    try:
        shards = json.loads((out / MANIFEST).read_text()).get("shards", [])
        return {Path(e["file"]).name for e in shards if str(e["file"]).startswith(f"{DATA_DIR}/")}
    except (OSError, ValueError, AttributeError, KeyError, TypeError):
        return set()


def _holds(dst: Path, src: Path, entry: dict[str, Any]) -> bool:
    """Whether ``dst`` already has the bytes of part ``src`` (same file, or same size and sha256)."""
    try:
        if os.path.samefile(dst, src):
            return True
        return dst.stat().st_size == entry["bytes"] and sha256_file(dst) == entry["sha256"]
    except OSError:
        return False


def _place(src: Path, dst: Path) -> None:
    """Put part ``src`` at ``dst`` whole: a hard link (or copy) to a temporary, then a rename."""
    tmp = temp_path(dst)
    try:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copy2(src, tmp)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


def _remove_unlisted(data: Path, names: set[str]) -> None:
    """Delete the shards in ``data`` that the (new) manifest does not list."""
    for p in data.glob("*.parquet"):
        if p.name not in names:
            p.unlink(missing_ok=True)
