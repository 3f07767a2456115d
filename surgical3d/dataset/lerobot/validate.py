"""Checking a LeRobot v3.0 folder (:func:`validate_lerobot`): layout, schema, counts, indexes,
stats recomputed from the frames."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .features import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    IMAGE_TYPE,
    INFO_PATH,
    STAT_KEYS,
    STATS_PATH,
    STATS_TOLERANCE,
    TASKS_PATH,
    arrow_schema,
    column_array,
    decode_png,
    feature_problem,
    numeric_stats,
    ordered,
)
from .reader import episode_files


def validate_lerobot(root: str | Path) -> list[str]:
    """Every problem found in a v3.0 dataset, one line each naming the file (and episode/row); [] = valid."""
    return _Validator(Path(root)).run()


class _Validator:
    def __init__(self, root: Path):
        self.root = root
        self.problems: list[str] = []

    def add(self, path: Path | str, message: str) -> None:
        self.problems.append(f"{path}: {message}")

    def run(self) -> list[str]:
        info = self.check_info()
        if info is None:
            return self.problems
        tasks = self.check_tasks(info)
        episodes, ranges_ok = self.check_episodes(info, tasks)
        data = self.check_data(info, episodes, ranges_ok, tasks)
        if data is not None:
            self.check_stats(info, episodes, data)
        return self.problems

    def check_info(self) -> dict[str, Any] | None:
        path = self.root / INFO_PATH
        try:
            info = json.loads(path.read_text())
        except FileNotFoundError:
            self.add(path, "missing")
            return None
        except (OSError, ValueError) as err:
            self.add(path, f"unreadable JSON ({err})")
            return None
        required = (
            "codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size",
            "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "robot_type", "splits",
        )  # fmt: skip
        missing = [k for k in required if k not in info]
        if missing:
            self.add(path, f"missing fields {missing}")
            return None
        if info["codebase_version"] != CODEBASE_VERSION:
            self.add(path, f"codebase_version = {info['codebase_version']!r}, expected {CODEBASE_VERSION!r}")
            return None
        if info["data_path"] != DATA_PATH:
            self.add(path, f"data_path = {info['data_path']!r}, expected {DATA_PATH!r}")
        if not isinstance(info["fps"], int) or info["fps"] <= 0:
            self.add(path, f"fps = {info['fps']!r}: must be an int > 0")
            return None
        if info["splits"] != {"train": f"0:{info['total_episodes']}"}:
            self.add(path, f"splits = {info['splits']!r}, expected {{'train': '0:{info['total_episodes']}'}}")
        bad = False
        for name, ft in info["features"].items():
            problem = feature_problem(name, ft)
            if problem:
                self.add(path, problem)
                bad = True
        for name, ft in DEFAULT_FEATURES.items():
            got = info["features"].get(name)
            if got is None or {k: got.get(k) for k in ft} != ft:
                self.add(path, f"default feature {name!r} = {got!r}, expected {ft}")
                bad = True
        return None if bad and not all(k in info["features"] for k in DEFAULT_FEATURES) else info

    def check_tasks(self, info: Mapping[str, Any]) -> list[str]:
        path = self.root / TASKS_PATH
        try:
            cols = pq.read_table(path).to_pydict()
        except FileNotFoundError:
            self.add(path, "missing")
            return []
        except (OSError, pa.ArrowException) as err:
            self.add(path, f"unreadable parquet ({type(err).__name__})")
            return []
        if set(cols) != {"task", "task_index"}:
            self.add(path, f"columns {sorted(cols)}, expected ['task', 'task_index']")
            return []
        if sorted(cols["task_index"]) != list(range(len(cols["task"]))):
            self.add(path, f"task_index {cols['task_index']} must be 0..{len(cols['task']) - 1}, each once")
            return []
        if len(set(cols["task"])) != len(cols["task"]):
            self.add(path, "task strings must be unique")
        if info["total_tasks"] != len(cols["task"]):
            self.add(
                self.root / INFO_PATH, f"total_tasks = {info['total_tasks']} but {TASKS_PATH} holds {len(cols['task'])}"
            )
        return [t for _, t in sorted(zip(cols["task_index"], cols["task"]))]

    def check_episodes(self, info: Mapping[str, Any], tasks: list[str]) -> tuple[list[dict[str, Any]], bool]:
        files = episode_files(self.root)
        if not files:
            self.add(self.root / EPISODES_PATH.format(chunk_index=0, file_index=0), "missing")
            return [], False
        episodes = []
        for path in files:
            try:
                rows = pq.read_table(path).to_pylist()
            except (OSError, pa.ArrowException) as err:
                self.add(path, f"unreadable parquet ({type(err).__name__})")
                return [], False
            chunk, file = int(path.parent.name[6:]), int(path.stem[5:])
            for r in rows:
                needed = (
                    "episode_index",
                    "tasks",
                    "length",
                    "data/chunk_index",
                    "data/file_index",
                    "dataset_from_index",
                    "dataset_to_index",
                )
                lost = [k for k in needed if k not in r]
                if lost:
                    self.add(path, f"missing columns {lost}")
                    return [], False
                if (r.get("meta/episodes/chunk_index"), r.get("meta/episodes/file_index")) != (chunk, file):
                    self.add(
                        path,
                        f"episode {r['episode_index']}: meta/episodes/chunk_index, file_index do not name this file",
                    )
                for t in r["tasks"]:
                    if t not in tasks:
                        self.add(path, f"episode {r['episode_index']}: task {t!r} is not in {TASKS_PATH}")
                r["_file"] = path
                episodes.append(r)
        episodes.sort(key=lambda r: r["episode_index"])
        indices = [r["episode_index"] for r in episodes]
        if indices != list(range(len(episodes))):
            self.add(files[0].parent.parent, f"episode_index values {indices} must be 0..{len(episodes) - 1}")
            return episodes, False
        if info["total_episodes"] != len(episodes):
            self.add(
                self.root / INFO_PATH,
                f"total_episodes = {info['total_episodes']} but meta/episodes holds {len(episodes)}",
            )
        ok = True
        expected_from = 0
        for r in episodes:
            f, t = r["dataset_from_index"], r["dataset_to_index"]
            if f != expected_from or t - f != r["length"] or r["length"] <= 0:
                self.add(
                    r["_file"],
                    f"episode {r['episode_index']}: dataset_from_index..dataset_to_index = {f}..{t} with length "
                    f"{r['length']}, expected {expected_from}..{expected_from + r['length']} (contiguous episodes)",
                )
                ok = False
            expected_from = f + r["length"] if ok else expected_from + r["length"]
        return episodes, ok

    def check_data(
        self, info: Mapping[str, Any], episodes: list[dict[str, Any]], ranges_ok: bool, tasks: list[str]
    ) -> dict[str, np.ndarray] | None:
        """Check every data file; return all columns (images decoded) when all are readable."""
        feats = info["features"]
        schema = arrow_schema(feats) if all(feature_problem(n, f) is None for n, f in feats.items()) else None
        by_file: dict[tuple[int, int], list[dict[str, Any]]] = {}
        for r in episodes:
            by_file.setdefault((r["data/chunk_index"], r["data/file_index"]), []).append(r)
        referenced = {self.root / DATA_PATH.format(chunk_index=c, file_index=f) for c, f in by_file}
        for stray in sorted((self.root / "data").glob("**/*.parquet")):
            if stray not in referenced:
                self.add(stray, "not referenced by any episode in meta/episodes")
        columns: dict[str, list[np.ndarray]] = {k: [] for k in feats}
        complete = schema is not None and ranges_ok
        rows_seen = 0
        for (c, f), eps in sorted(by_file.items()):
            path = self.root / DATA_PATH.format(chunk_index=c, file_index=f)
            if not path.exists():
                self.add(path, f"missing (episodes {[r['episode_index'] for r in eps]} point at it)")
                complete = False
                continue
            try:
                table = pq.read_table(path)
            except (OSError, pa.ArrowException) as err:
                self.add(path, f"unreadable parquet ({type(err).__name__})")
                complete = False
                continue
            rows_seen += table.num_rows
            if schema is None or not self.check_schema(path, table.schema, schema):
                complete = False
                continue
            if not ranges_ok:
                continue
            first = eps[0]["dataset_from_index"]
            if [r["episode_index"] for r in eps] != list(range(eps[0]["episode_index"], eps[-1]["episode_index"] + 1)):
                self.add(path, "its episodes are not consecutive")
            expected_rows = sum(r["length"] for r in eps)
            if table.num_rows != expected_rows:
                self.add(path, f"{table.num_rows} rows but its episodes hold {expected_rows} frames")
                complete = False
                continue
            decoded = self.decode_file(path, table, feats, first)
            if decoded is None:
                complete = False
                continue
            for r in eps:
                self.check_episode_rows(path, r, decoded, first, info["fps"], tasks)
            for k in feats:
                columns[k].append(decoded[k])
        if rows_seen != info["total_frames"] and all(
            (self.root / DATA_PATH.format(chunk_index=c, file_index=f)).exists() for c, f in by_file
        ):
            self.add(
                self.root / INFO_PATH, f"total_frames = {info['total_frames']} but the data files hold {rows_seen} rows"
            )
        if not complete or not episodes:
            return None
        return {k: np.concatenate(v) for k, v in columns.items()}

    def check_schema(self, path: Path, got: pa.Schema, want: pa.Schema) -> bool:
        ok = True
        for field in want:
            if field.name not in got.names:
                self.add(path, f"column {field.name!r} declared in {INFO_PATH} is missing")
                ok = False
            elif not got.field(field.name).type.equals(field.type):
                have = _describe(got.field(field.name).type)
                self.add(path, f"column {field.name!r} has type {have}, {INFO_PATH} declares {_describe(field.type)}")
                ok = False
        for name in got.names:
            if name not in want.names:
                self.add(path, f"column {name!r} is not declared in {INFO_PATH}")
                ok = False
        if ok and (got.metadata or {}).get(b"huggingface") != want.metadata[b"huggingface"]:
            self.add(path, "the 'huggingface' schema metadata does not match the features")
        return ok

    def decode_file(
        self, path: Path, table: pa.Table, feats: Mapping[str, Any], first: int
    ) -> dict[str, np.ndarray] | None:
        out: dict[str, np.ndarray] = {}
        ok = True
        for key, ft in feats.items():
            if ft["dtype"] != "image":
                out[key] = column_array(table.column(key), ft)
                continue
            imgs = []
            for r, cell in enumerate(table.column(key).to_pylist()):
                img = decode_png(cell and cell.get("bytes"), ft["shape"])
                if img is None:
                    self.add(
                        path, f"row {r} (index {first + r}): column {key!r}: image does not decode to {ft['shape']}"
                    )
                    ok = False
                    break
                imgs.append(img)
            if ok:
                out[key] = np.stack(imgs)
        return out if ok else None

    def check_episode_rows(
        self, path: Path, ep: Mapping[str, Any], data: Mapping[str, np.ndarray], first: int, fps: int, tasks: list[str]
    ) -> None:
        e, lo, n = ep["episode_index"], ep["dataset_from_index"] - first, ep["length"]
        frame_index = np.arange(n, dtype=np.int64)
        expected = {
            "episode_index": np.full(n, e),
            "frame_index": frame_index,
            "index": np.arange(ep["dataset_from_index"], ep["dataset_to_index"]),
            "timestamp": (frame_index / fps).astype(np.float32),
        }
        if len(ep["tasks"]) == 1 and ep["tasks"][0] in tasks:
            expected["task_index"] = np.full(n, tasks.index(ep["tasks"][0]))
        for key, want in expected.items():
            got = data[key][lo : lo + n, 0]
            bad = np.flatnonzero(got != want)
            if bad.size:
                r = int(bad[0])
                self.add(path, f"row {lo + r} (episode {e}): {key} = {got[r]} but expected {want[r]}")

    def check_stats(
        self, info: Mapping[str, Any], episodes: list[dict[str, Any]], data: Mapping[str, np.ndarray]
    ) -> None:
        feats = info["features"]
        recomputed = {k: _recompute(v, feats[k]) for k, v in data.items()}
        path = self.root / STATS_PATH
        try:
            stored = json.loads(path.read_text())
        except FileNotFoundError:
            self.add(path, "missing")
            stored = None
        except (OSError, ValueError) as err:
            self.add(path, f"unreadable JSON ({err})")
            stored = None
        if stored is not None:
            for key, stats in recomputed.items():
                self.compare(path, f"{key}/", stored.get(key), stats)
        for ep in episodes:
            lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
            where = f"{ep['_file']}: episode {ep['episode_index']}"
            for key in feats:
                stats = _recompute(data[key][lo:hi], feats[key])
                got = {s: ep[f"stats/{key}/{s}"] for s in STAT_KEYS if f"stats/{key}/{s}" in ep}
                self.compare(where, f"stats/{key}/", got or None, stats)

    def compare(self, where: Path | str, prefix: str, got: Any, want: Mapping[str, np.ndarray]) -> None:
        if not isinstance(got, Mapping):
            self.add(where, f"{prefix.rstrip('/')}: stats missing")
            return
        for stat, value in want.items():
            if stat not in got:
                self.add(where, f"{prefix}{stat}: missing")
                continue
            try:
                arr = np.asarray(got[stat], dtype=np.float64)
            except (TypeError, ValueError):
                arr = np.zeros(0)
            if arr.shape != value.shape:
                self.add(where, f"{prefix}{stat}: shape {arr.shape}, expected {value.shape}")
                continue
            diff = np.abs(arr - value)
            if not np.all(diff <= STATS_TOLERANCE):
                i = np.unravel_index(int(np.argmax(np.where(np.isnan(diff), np.inf, diff))), diff.shape)
                at = "[" + ", ".join(str(int(j)) for j in i) + "]"
                self.add(
                    where,
                    f"{prefix}{stat}{at} = {float(arr[i])!r} but the data give {float(value[i])!r} (tolerance {STATS_TOLERANCE})",
                )


def _describe(t: pa.DataType) -> str:
    """An Arrow column type in features terms: ``image``, ``float32 [7]``, ``int64``."""
    if t.equals(IMAGE_TYPE):
        return "image"
    if pa.types.is_fixed_size_list(t):
        return f"{_describe(t.value_type)} [{t.list_size}]"
    try:
        return np.dtype(t.to_pandas_dtype()).name
    except (NotImplementedError, TypeError):
        return str(t)


def _recompute(values: np.ndarray, ft: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Stats straight from the decoded values (no histograms): images per channel (3, 1, 1) in [0, 1]."""
    if ft["dtype"] != "image":
        return numeric_stats(values)
    x = values.reshape(-1, 3).astype(np.float64) / 255.0
    stats = {k: v.reshape(3, 1, 1) for k, v in numeric_stats(x).items() if k != "count"}
    stats["count"] = np.array([len(values)], dtype=np.int64)
    return ordered(stats)
