"""``StereoPairs``: shards as a torch dataset of DUSt3R / MASt3R view pairs, map-style or streaming.

Map-style (``StereoPairs(...)``): item ``i`` is global row ``i`` (sources, files, row groups,
rows in order), or with mixing weights the ``i``-th pair of the epoch's draw; DUSt3R's batched
aspect sampler may pass ``(i, ar_idx)``. ``pair(file, row_group, row)`` reads one row directly.

Streaming (``StereoPairs(..., streaming=True)`` → :class:`StreamingStereoPairs`, an
``IterableDataset``): each epoch shuffles the row groups (seed, epoch), deals them round-robin
to the ranks, and passes each rank's rows through a seeded shuffle buffer. That gives one
delivery order per (epoch, rank) that does not depend on the number of DataLoader workers:
worker ``w`` of ``W`` yields the blocks of ``batch_size`` consecutive positions whose block
number is ``w`` mod ``W``, which is the order in which a DataLoader with that batch size
collects them. Every row is delivered exactly once per epoch over all ranks and workers (with
``drop_last=False`` and no mixing weights), and ``state_dict`` / ``load_state_dict`` resume
from any position.

DataLoader notes: each ``iter(loader)`` must see the dataset's current epoch and resume point,
so use ``persistent_workers=False`` (the default). Do not call ``cv2.setNumThreads`` in a
forked worker: with OpenCV's pthreads pool started in the parent it deadlocks.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from ..errors import DatasetError, ShardError, check_policy
from .geometry import closest_bucket, parse_resolution
from .index import RowReader, Source, build_index, handle_bad, resolve_source
from .views import RowDecodeError, ViewOptions, make_pair

log = logging.getLogger(__name__)

STATE_FORMAT = "surgical3d.StereoPairs/1"

# Tags that keep the random streams of different purposes apart.
_UNITS, _SOURCE, _BUFFER, _BUCKET, _MAP_ITEM, _STREAM_ITEM = range(6)

Pair = tuple[dict[str, Any], dict[str, Any]]


def largest_remainder(total: int, weights: Sequence[float]) -> list[int]:
    """Integer counts summing to ``total`` in proportion to ``weights``."""
    w = np.asarray(weights, dtype=np.float64)
    raw = total * w / w.sum()
    counts = np.floor(raw).astype(np.int64)
    for k in np.argsort(-(raw - counts), kind="stable")[: total - int(counts.sum())]:
        counts[k] += 1
    return [int(c) for c in counts]


def shuffle_buffer_order(rows: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """The order a shuffle buffer of ``size`` gives ``rows`` (1-D): fill it, then emit a random
    slot and refill that slot with the next row; drain the rest in random order at the end."""
    if size <= 1 or len(rows) <= 1:
        return rows.copy()
    seq = rows.tolist()
    buf = seq[:size]
    picks = rng.integers(0, len(buf), size=max(0, len(seq) - len(buf))).tolist()
    out = []
    for x, j in zip(seq[len(buf) :], picks):
        out.append(buf[j])
        buf[j] = x
    out.extend(buf[k] for k in rng.permutation(len(buf)))
    return np.asarray(out, dtype=rows.dtype)


class StereoPairs(Dataset):
    """Stereo pairs of one or more surgical3d datasets as DUSt3R / MASt3R view dicts.

    Args:
        paths: one dataset or a list of datasets; each a dataset directory (its manifest lists
            the shards), a directory of shards, a shard file, a glob, or a list of those.
        split: the split to read ("train", "val", "test"; None = all shards).
        resolution: 512 (DUSt3R's 512-wide aspect buckets), 224, (W, H), a list of (W, H)
            buckets, or None for the stored size.
        weights: mixing weights, one per dataset (e.g. [0.7, 0.3]); an epoch then draws
            ``num_samples`` pairs, ``round(weight * num_samples)`` from each dataset (rows
            repeat when a dataset is smaller than its share). None: every row once.
        num_samples: epoch size with ``weights`` (default: all rows of all datasets).
        names: the ``dataset`` value of each dataset's views (default: directory name).
        is_metric_scale: ``is_metric_scale`` of each dataset's views (bool or one per dataset).
        crop: "center" or "random" crop window; crop_zoom: (lo, hi) >= 1, the window shrunk by
            a zoom drawn log-uniformly per pair (finer pixels, larger disparities); color_jitter: (b, c, s, h) or None (RGB only);
            swap_prob: probability of swapping left and right; hflip_prob: probability of
            mirroring the pair left-right (views.mirror_view); with_instances / with_confidence:
            add ``instance_mask`` / ``confidence`` to each view (see views.ViewOptions).
        seed: seeds the crop, jitter, swap, mirror, bucket and mixing draws and the streaming shuffles.
        on_bad_files: "error" raises ShardError naming the file (and row group); "warn" logs a
            warning and skips the file, row group or row; "skip" skips silently. Map-style
            items of a damaged row are replaced by the next readable pair; streaming drops them.
        streaming: return a :class:`StreamingStereoPairs` (an IterableDataset) instead.
        shuffle, shuffle_buffer, batch_size, rank, world_size: streaming only, see there.

    Items are ``(view1, view2)``; see :func:`surgical3d.data.views.make_pair` for the keys,
    plus ``idx`` (index, bucket, view number), ``dataset``, ``is_metric_scale``, ``rng``.
    """

    def __new__(cls, *args: Any, streaming: bool = False, **kwargs: Any):
        if streaming and cls is StereoPairs:
            cls = StreamingStereoPairs
        return object.__new__(cls)

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path | Sequence[str | Path]],
        split: str | None = "train",
        resolution: int | tuple[int, int] | Sequence[tuple[int, int]] | None = 512,
        *,
        weights: Sequence[float] | None = None,
        num_samples: int | None = None,
        names: Sequence[str] | None = None,
        is_metric_scale: bool | Sequence[bool] = True,
        crop: str = "center",
        crop_zoom: tuple[float, float] = (1.0, 1.0),
        color_jitter: tuple[float, float, float, float] | None = None,
        swap_prob: float = 0.0,
        hflip_prob: float = 0.0,
        with_instances: bool = False,
        with_confidence: bool = False,
        seed: int = 0,
        on_bad_files: str = "error",
        streaming: bool = False,
        shuffle: bool = True,
        shuffle_buffer: int = 64,
        batch_size: int = 1,
        rank: int | None = None,
        world_size: int | None = None,
    ):
        specs = [paths] if isinstance(paths, str | Path) else list(paths)
        if not specs:
            raise DatasetError("<paths>", "no dataset given")
        self.on_bad_files = check_policy(on_bad_files)
        if crop not in ("center", "random"):
            raise ValueError(f"crop = {crop!r}; known: center, random")
        zoom = tuple(float(z) for z in crop_zoom)
        if len(zoom) != 2 or not all(math.isfinite(z) and z >= 1.0 for z in zoom) or zoom[0] > zoom[1]:
            raise ValueError(f"crop_zoom = {tuple(crop_zoom)}: need (lo, hi) with 1 <= lo <= hi")
        if not 0.0 <= swap_prob <= 1.0:
            raise ValueError(f"swap_prob = {swap_prob}: must lie in [0, 1]")
        if not 0.0 <= hflip_prob <= 1.0:
            raise ValueError(f"hflip_prob = {hflip_prob}: must lie in [0, 1]")
        if weights is not None and (len(weights) != len(specs) or any(w <= 0 for w in weights)):
            raise ValueError(f"weights = {list(weights)}: need one positive weight per dataset ({len(specs)})")
        metric = [is_metric_scale] * len(specs) if isinstance(is_metric_scale, bool) else list(is_metric_scale)
        if len(metric) != len(specs):
            raise ValueError(f"is_metric_scale: need one flag per dataset ({len(specs)})")
        sources = []
        for k, spec in enumerate(specs):
            name, files = resolve_source(spec, split)
            if not files:
                raise DatasetError(
                    spec if isinstance(spec, str | Path) else "<paths>", f"no {split or ''} shards".replace("  ", " ")
                )
            sources.append(
                Source(
                    names[k] if names else name, files, None if weights is None else float(weights[k]), bool(metric[k])
                )
            )
        self.index = build_index(sources, self.on_bad_files)
        for s, src in enumerate(sources):
            if self.index.rows_of_source(s) == 0:
                raise DatasetError(src.files[0][0].parent, f"dataset {src.name!r}: no readable {split} rows")
        self.split, self.seed = split, int(seed)
        self.resolutions = parse_resolution(resolution)
        self.weights = None if weights is None else [float(w) for w in weights]
        self.num_samples = int(num_samples) if num_samples is not None else self.index.num_rows
        if self.num_samples < 1:
            raise ValueError(f"num_samples = {num_samples}: must be >= 1")
        self.options = ViewOptions(
            crop,
            None if color_jitter is None else cast(tuple[float, float, float, float], tuple(color_jitter)),
            float(swap_prob),
            with_instances,
            with_confidence,
            float(hflip_prob),
            cast(tuple[float, float], zoom),
        )
        self.shuffle, self.shuffle_buffer = bool(shuffle), int(shuffle_buffer)
        if batch_size < 1:
            raise ValueError(f"batch_size = {batch_size}: must be >= 1")
        self.batch_size = int(batch_size)
        self._rank, self._world_size = rank, world_size
        self._epoch = 0
        self._reader = RowReader(self.index, self.options.columns())
        self._plans: dict[tuple[int, bool], list[np.ndarray]] = {}

    # ----------------------------------------------------------------------------------------
    # Epoch plans (metadata only)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch: it seeds the augmentations, the mixing draw and the shuffles."""
        self._epoch = int(epoch)

    @property
    def epoch(self) -> int:
        return self._epoch

    def _units(self, epoch: int, shuffle: bool) -> list[np.ndarray]:
        """The epoch's work units: arrays of global row ids, each inside one row group."""
        key = (epoch, shuffle)
        if key in self._plans:
            return self._plans[key]
        idx = self.index
        if self.weights is None:
            order = (
                np.random.default_rng([self.seed, epoch, _UNITS]).permutation(idx.num_row_groups)
                if shuffle
                else np.arange(idx.num_row_groups)
            )
            units = [idx.rg_start[g] + np.arange(idx.rg_rows[g]) for g in order]
        else:
            units = []
            for s, need in enumerate(largest_remainder(self.num_samples, self.weights)):
                rng = np.random.default_rng([self.seed, epoch, _SOURCE, s])
                groups = np.flatnonzero(idx.rg_source == s)
                while need > 0:
                    for g in rng.permutation(groups):
                        n = int(idx.rg_rows[g])
                        rows = idx.rg_start[g] + (np.arange(n) if need >= n else np.sort(rng.permutation(n)[:need]))
                        units.append(rows)
                        need -= len(rows)
                        if need == 0:
                            break
            if shuffle:
                perm = np.random.default_rng([self.seed, epoch, _UNITS]).permutation(len(units))
                units = [units[k] for k in perm]
        self._plans = {key: units}  # one epoch at a time
        return units

    def _map_rows(self) -> np.ndarray | None:
        if self.weights is None:
            return None
        units = self._units(self._epoch, False)
        return np.concatenate(units) if units else np.zeros(0, np.int64)

    # ----------------------------------------------------------------------------------------
    # Items

    def _bucket_for(self, row: dict[str, Any]) -> int:
        assert self.resolutions is not None
        if len(self.resolutions) == 1:
            return 0
        W, H = row.get("width"), row.get("height")
        if not (isinstance(W, int) and isinstance(H, int) and W > 0 and H > 0):
            raise RowDecodeError("width", f"= {W!r}, height = {H!r}: must be positive whole numbers of pixels")
        return closest_bucket(self.resolutions, W, H)

    def _build(self, row_id: int, rng: np.random.Generator, position: int, ar_idx: int | None) -> Pair:
        """Read, decode and transform one row; damaged data raises ShardError naming file and row group."""
        import cv2

        row = self._reader.row(row_id)
        seed = int(rng.integers(2**62))
        try:
            if self.resolutions is None:
                ar, res = 0, None
            else:
                ar = self._bucket_for(row) if ar_idx is None else int(ar_idx) % len(self.resolutions)
                res = self.resolutions[ar]
            v1, v2 = make_pair(row, res, rng, self.options)
        except RowDecodeError as err:
            path, group, r = self._reader.where(row_id)
            raise ShardError(path, f"row group {group}: {err.column} {err.reason}", row=r) from err
        except (ValueError, TypeError, KeyError, IndexError, ArithmeticError, np.linalg.LinAlgError, cv2.error) as err:
            # Any other damage of the row's values (a singular pose, a cell OpenCV rejects, ...).
            path, group, r = self._reader.where(row_id)
            reason = " ".join(str(err).split())
            raise ShardError(
                path, f"row group {group}: cannot build the pair ({type(err).__name__}: {reason})", row=r
            ) from err
        src = self.index.sources[int(self.index.rg_source[self.index.locate(row_id)[0]])]
        for k, v in enumerate((v1, v2)):
            v["idx"] = (int(position), ar, k)
            v["dataset"] = src.name
            v["is_metric_scale"] = src.is_metric_scale
            v["rng"] = seed
        return v1, v2

    def __len__(self) -> int:
        return self.index.num_rows if self.weights is None else self.num_samples

    def __getitem__(self, idx: int | tuple[int, ...]) -> Pair:
        """(view1, view2) of item ``idx`` or ``(idx, ar_idx)``; ar_idx picks the resolution bucket."""
        i, ar = (int(idx[0]), int(idx[1])) if isinstance(idx, tuple) else (int(idx), None)
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"index {i} out of range for {n} pairs")
        i %= n
        rows = self._map_rows()
        for attempt in range(n):
            j = (i + attempt) % n
            row_id = int(j if rows is None else rows[j])
            if self.index.locate(row_id)[0] in self._reader.bad:
                continue
            rng = np.random.default_rng([self.seed, self._epoch, _MAP_ITEM, j])
            try:
                return self._build(row_id, rng, i, ar)
            except ShardError as err:
                handle_bad(err, self.on_bad_files)
        raise DatasetError(self.index.files[0].parent, "no readable pair left")

    def pair(self, file: int | str | Path, row_group: int, row: int, ar_idx: int | None = None) -> Pair:
        """(view1, view2) of row ``row`` of row group ``row_group`` of a shard (index into
        ``self.index.files`` or its path); raises ShardError on damaged data, whatever ``on_bad_files``."""
        row_id = self.index.row_id(file, row_group, row)
        rng = np.random.default_rng([self.seed, self._epoch, _MAP_ITEM, row_id])
        return self._build(row_id, rng, row_id, ar_idx)

    @property
    def files(self) -> list[Path]:
        """The readable shard files, in index order."""
        return list(self.index.files)


class StreamingStereoPairs(StereoPairs, IterableDataset):
    """Streaming :class:`StereoPairs`: an IterableDataset for DataLoader workers and ranks.

    Extra args (also accepted by ``StereoPairs(..., streaming=True)``):
        shuffle: shuffle row groups and rows each epoch (False: stored order, dealt to ranks).
        shuffle_buffer: rows in the shuffle buffer (1 = row-group shuffle only). A worker keeps
            the undecoded rows of the buffer it will serve, ~buffer x row bytes in all.
        batch_size: the DataLoader's batch size; workers take turns in blocks of it, so the
            DataLoader's output is the epoch order whatever the worker count, and resolution
            buckets are drawn per block (one shape per batch).
        rank, world_size: this process's place among distributed ranks (default: from
            torch.distributed when initialised, else 0 of 1).

    Call ``set_epoch(e)`` before each epoch. Resume: save ``state_dict(consumed=n)`` (n = pairs
    this rank took from its loader this epoch; omit it when iterating in-process, where it is
    tracked; it also equals the last delivered ``idx[0] + 1``), and call ``load_state_dict``
    on a dataset of the same configuration before the loader is created.
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._start, self._start_epoch, self._position = 0, 0, 0
        self._orders: dict[tuple[int, int, int], np.ndarray] = {}

    def _world(self) -> tuple[int, int]:
        if self._world_size is not None:
            rank, world = int(self._rank or 0), int(self._world_size)
        else:
            import torch.distributed as dist

            if dist.is_available() and dist.is_initialized():
                rank, world = dist.get_rank(), dist.get_world_size()
            else:
                rank, world = int(self._rank or 0), 1
        if not 0 <= rank < world:
            raise ValueError(f"rank {rank} outside world_size {world}")
        return rank, world

    def epoch_order(self, epoch: int | None = None) -> np.ndarray:
        """Global row ids (1-D int64) in the order this rank delivers them in ``epoch``."""
        epoch = self._epoch if epoch is None else int(epoch)
        rank, world = self._world()
        key = (epoch, rank, world)
        if key not in self._orders:
            units = self._units(epoch, self.shuffle)[rank::world]
            rows = np.concatenate(units).astype(np.int64) if units else np.zeros(0, np.int64)
            if self.shuffle:
                rows = shuffle_buffer_order(
                    rows, self.shuffle_buffer, np.random.default_rng([self.seed, epoch, _BUFFER, rank])
                )
            self._orders = {key: rows}
        return self._orders[key]

    def __len__(self) -> int:
        return len(self.epoch_order())

    def _bucket_at(self, epoch: int, position: int) -> int | None:
        if self.resolutions is None or len(self.resolutions) == 1:
            return None
        rank, _ = self._world()
        rng = np.random.default_rng([self.seed, epoch, _BUCKET, rank, position // self.batch_size])
        return int(rng.integers(len(self.resolutions)))

    def __iter__(self) -> Iterator[Pair]:
        epoch = self._epoch
        order = self.epoch_order(epoch)
        start = self._start if self._start_epoch == epoch else 0
        info = get_worker_info()
        workers, worker = (1, 0) if info is None else (info.num_workers, info.id)
        positions = np.arange(start, len(order))
        mine = positions[((positions - start) // self.batch_size) % workers == worker]
        self._reader.expect(order[mine])
        rank, _ = self._world()
        if info is None:
            self._position, self._start_epoch = start, epoch
        for p in mine.tolist():
            row_id = int(order[p])
            g = self.index.locate(row_id)[0]
            if g in self._reader.bad:
                self._reader.drop(row_id)
                continue
            rng = np.random.default_rng([self.seed, epoch, _STREAM_ITEM, rank, p])
            try:
                item = self._build(row_id, rng, p, self._bucket_at(epoch, p))
            except ShardError as err:
                self._reader.drop(row_id)
                handle_bad(err, self.on_bad_files)
                continue
            if info is None:
                self._position, self._start_epoch = p + 1, epoch
            yield item
        if info is None:
            self._start, self._position, self._start_epoch = 0, len(order), epoch

    def __getitem__(self, idx: int | tuple[int, ...]) -> Pair:
        """Random access as in :class:`StereoPairs` (global row order; not the stream's order)."""
        return StereoPairs.__getitem__(self, idx)

    # ----------------------------------------------------------------------------------------
    # Resumption

    def _config(self) -> dict[str, Any]:
        rank, world = self._world()
        cfg = {
            "seed": self.seed,
            "rank": rank,
            "world_size": world,
            "shuffle": self.shuffle,
            "shuffle_buffer": self.shuffle_buffer,
            "fingerprint": self.index.fingerprint(),
            "weights": self.weights,
            "num_samples": self.num_samples,
        }
        if self.resolutions is not None and len(self.resolutions) > 1:
            cfg["batch_size"] = self.batch_size
        return cfg

    def state_dict(self, consumed: int | None = None) -> dict[str, Any]:
        """Where this rank stands: {format, epoch, consumed, and the configuration it depends on}.

        ``consumed``: pairs this rank's training loop has taken in the current epoch; None uses
        the count tracked by in-process iteration (a DataLoader with workers iterates copies,
        so pass it then).
        """
        pos = self._position if consumed is None else int(consumed)
        if consumed is None and self._start_epoch != self._epoch:
            pos = 0
        n = len(self.epoch_order())
        if not 0 <= pos <= n:
            raise ValueError(f"consumed = {pos}: this epoch has {n} pairs on this rank")
        return {"format": STATE_FORMAT, "epoch": self._epoch, "consumed": pos, **self._config()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from ``state`` (from :meth:`state_dict`): the next iteration of its epoch
        starts at the first pair not yet consumed. Raises DatasetError if the dataset, seed,
        ranks or shuffle differ from those the state was saved with."""
        if state.get("format") != STATE_FORMAT:
            raise DatasetError("<state_dict>", f"format {state.get('format')!r}, expected {STATE_FORMAT!r}")
        for key, value in self._config().items():
            if state.get(key) != value:
                raise DatasetError(
                    "<state_dict>",
                    f"{key} was {state.get(key)!r} when saved, this dataset has "
                    f"{value!r}; resume with the same data and configuration",
                )
        self._epoch = int(state["epoch"])
        n = len(self.epoch_order())
        consumed = int(state["consumed"])
        if not 0 <= consumed <= n:
            raise DatasetError("<state_dict>", f"consumed = {consumed}: epoch {self._epoch} has {n} pairs")
        self._start, self._start_epoch, self._position = consumed, self._epoch, consumed
