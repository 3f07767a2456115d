"""Writing LeRobot v3.0: one staging parquet per episode (:func:`write_episode`), then the
v3.0 layout from them (:func:`finalize_lerobot`)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ...errors import DatasetError
from ..codec import encode_rgb
from ..layout import atomic_write
from .features import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    IMAGE_TYPE,
    INFO_PATH,
    PNG_COMPRESSION,
    STAGING_KEY,
    STAGING_PATTERN,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_FILES_SIZE_IN_MB,
    arrow_schema,
    column_array,
    image_hist,
    lerobot_features,
    numeric_stats,
    staging_name,
    stats_from_hist,
    stats_json,
)


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="snappy", write_statistics=True)
    return sink.getvalue().to_pybytes()


def write_episode(
    staging_dir: str | Path,
    episode_index: int,
    frames: Mapping[str, np.ndarray],
    features: Mapping[str, Any],
    task: str,
    fps: int,
) -> Path:
    """Write one episode's staging parquet ``staging_dir/episode-{index:06d}.parquet`` atomically.

    ``frames`` maps each user feature to a (T, *shape) array of its dtype (images (T, H, W, 3)
    uint8, PNG-encoded here). ``timestamp`` (frame_index / fps, float32), ``frame_index`` and
    ``episode_index`` are filled here; ``index`` and ``task_index`` are -1 until finalize.
    The episode stats go in the schema metadata. Returns the path."""
    if isinstance(episode_index, bool) or not isinstance(episode_index, int) or episode_index < 0:
        raise DatasetError(staging_dir, f"episode_index = {episode_index!r}: must be an int >= 0")
    path = Path(staging_dir) / staging_name(episode_index)
    if isinstance(fps, bool) or not isinstance(fps, int) or fps <= 0:
        raise DatasetError(path, f"fps = {fps!r}: must be an int > 0")
    if not isinstance(task, str) or not task:
        raise DatasetError(path, f"task = {task!r}: must be a non-empty string")
    feats = lerobot_features(features, path)
    user = [k for k in feats if k not in DEFAULT_FEATURES]
    missing = [k for k in user if k not in frames]
    extra = [k for k in frames if k not in feats or k in DEFAULT_FEATURES]
    if missing or extra:
        raise DatasetError(path, f"frames keys: missing {missing}, not user features {extra}")
    lengths = {len(np.asarray(frames[k])) if np.ndim(frames[k]) else 0 for k in user}
    if len(lengths) != 1 or 0 in lengths:
        raise DatasetError(path, f"frames: every feature needs the same number T > 0 of frames, got {sorted(lengths)}")
    T = lengths.pop()
    columns: dict[str, pa.Array] = {}
    stats: dict[str, dict[str, np.ndarray]] = {}
    hists: dict[str, list[list[int]]] = {}
    for key in user:
        ft, arr = feats[key], np.asarray(frames[key])
        dtype = np.dtype("uint8") if ft["dtype"] == "image" else np.dtype(ft["dtype"])
        if arr.shape != (T, *ft["shape"]) or arr.dtype != dtype:
            raise DatasetError(
                path, f"frames[{key!r}]: {arr.shape} {arr.dtype} but the feature is ({T}, {ft['shape']}) {dtype}"
            )
        if ft["dtype"] == "image":
            cells = [
                {"bytes": encode_rgb(np.ascontiguousarray(img), "png", png_compression=PNG_COMPRESSION), "path": None}
                for img in arr
            ]
            columns[key] = pa.array(cells, type=IMAGE_TYPE)
            hist = image_hist(arr)
            hists[key] = hist.tolist()
            stats[key] = stats_from_hist(hist, T)
        else:
            columns[key] = _numeric_array(arr, ft)
            stats[key] = numeric_stats(arr)
    frame_index = np.arange(T, dtype=np.int64)
    defaults: dict[str, np.ndarray] = {
        "timestamp": (frame_index / fps).astype(np.float32),
        "frame_index": frame_index,
        "episode_index": np.full(T, episode_index, dtype=np.int64),
        "index": np.full(T, -1, dtype=np.int64),
        "task_index": np.full(T, -1, dtype=np.int64),
    }
    for key, values in defaults.items():
        columns[key] = pa.array(values)
        if key not in ("index", "task_index"):
            stats[key] = numeric_stats(values.reshape(T, 1))
    info: dict[str, Any] = {"episode_index": episode_index, "task": task, "fps": fps, "length": T, "features": feats}
    info["stats"] = stats_json(stats)
    info["image_histograms"] = hists
    schema = arrow_schema(feats)
    schema = schema.with_metadata({**schema.metadata, STAGING_KEY: json.dumps(info, sort_keys=True)})
    table = pa.Table.from_arrays([columns[k] for k in feats], schema=schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, _parquet_bytes(table))


def _numeric_array(arr: np.ndarray, ft: Mapping[str, Any]) -> pa.Array:
    if list(ft["shape"]) == [1]:
        return pa.array(arr.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), ft["shape"][0])


def _read_staging(path: Path) -> tuple[pa.Table, dict[str, Any]]:
    try:
        table = pq.read_table(path)
        info = json.loads(table.schema.metadata[STAGING_KEY])
    except (OSError, pa.ArrowException, KeyError, TypeError, ValueError) as err:
        raise DatasetError(path, f"not a readable staging episode ({type(err).__name__})") from err
    return table, info


# --------------------------------------------------------------------------- finalize


def _staging_paths(staging_dir: Path) -> list[Path]:
    found = {}
    if staging_dir.is_dir():
        for p in staging_dir.iterdir():
            m = STAGING_PATTERN.fullmatch(p.name)
            if m:
                found[int(m.group(1))] = p
    if not found:
        raise DatasetError(staging_dir, "no staging episodes (episode-NNNNNN.parquet)")
    n = max(found) + 1
    for i in range(n):
        if i not in found:
            raise DatasetError(
                staging_dir / staging_name(i), f"staging episode {i} is missing: episodes must be contiguous 0..{n - 1}"
            )
    return [found[i] for i in range(n)]


def _global_stats(
    feats: Mapping[str, Any], tables: list[pa.Table], infos: list[dict[str, Any]]
) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    total = sum(t.num_rows for t in tables)
    for key, ft in feats.items():
        if ft["dtype"] == "image":
            hist = sum(
                (np.asarray(i["image_histograms"][key], dtype=np.int64) for i in infos), np.zeros((3, 256), np.int64)
            )
            out[key] = stats_from_hist(hist, total)
        else:
            out[key] = numeric_stats(np.concatenate([column_array(t.column(key), ft) for t in tables]))
    return out


def finalize_lerobot(
    root: str | Path,
    features: Mapping[str, Any],
    fps: int,
    robot_type: str | None,
    staging_dir: str | Path,
    *,
    data_files_size_in_mb: float = 100,
    chunks_size: int = 1000,
    extra_info: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the v3.0 layout under ``root`` from the staging episodes 0..N-1 and return the info dict.

    Tasks get indices in order of first appearance. Episodes are never split across data files:
    a new file starts before an episode once the current file plus that episode would reach
    ``data_files_size_in_mb`` (measured as Arrow bytes, close to the file size since PNG bytes do
    not compress); a new chunk directory after ``chunks_size`` files. ``meta/info.json`` is removed
    first and written last, so its presence marks a finished dataset; data files of an earlier,
    larger finalize are removed."""
    root, staging_dir = Path(root), Path(staging_dir)
    feats = lerobot_features(features, root / INFO_PATH)
    if chunks_size < 1 or data_files_size_in_mb <= 0:
        raise DatasetError(
            root / INFO_PATH,
            f"chunks_size = {chunks_size}, data_files_size_in_mb = {data_files_size_in_mb}: must be > 0",
        )
    tables, infos = [], []
    for i, path in enumerate(_staging_paths(staging_dir)):
        table, info = _read_staging(path)
        if info.get("episode_index") != i or info.get("length") != table.num_rows:
            raise DatasetError(path, f"holds episode {info.get('episode_index')!r}, not {i}")
        if info.get("features") != feats:
            raise DatasetError(path, "features differ from the features given to finalize")
        if info.get("fps") != fps:
            raise DatasetError(path, f"fps = {info.get('fps')!r} but finalize was given fps = {fps}")
        tables.append(table)
        infos.append(info)

    tasks: dict[str, int] = {}
    for info in infos:
        tasks.setdefault(info["task"], len(tasks))
    files: list[list[pa.Table]] = []
    file_mb = 0.0
    episodes: list[dict[str, Any]] = []
    start = 0
    for e, (table, info) in enumerate(zip(tables, infos)):
        T = table.num_rows
        filled: dict[str, np.ndarray] = {
            "index": np.arange(start, start + T, dtype=np.int64),
            "task_index": np.full(T, tasks[info["task"]], dtype=np.int64),
        }
        for key, values in filled.items():
            table = table.set_column(list(feats).index(key), key, pa.array(values))
            info["stats"][key] = stats_json({key: numeric_stats(values.reshape(T, 1))})[key]
        tables[e] = table
        ep_mb = table.nbytes / 2**20
        if not files or (files[-1] and file_mb + ep_mb >= data_files_size_in_mb):
            files.append([])
            file_mb = 0.0
        files[-1].append(table)
        file_mb += ep_mb
        n = len(files) - 1
        row: dict[str, Any] = {
            "episode_index": e,
            "tasks": [info["task"]],
            "length": T,
            "data/chunk_index": n // chunks_size,
            "data/file_index": n % chunks_size,
            "dataset_from_index": start,
            "dataset_to_index": start + T,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        for key in feats:
            for stat, value in info["stats"].get(key, {}).items():
                row[f"stats/{key}/{stat}"] = value
        episodes.append(row)
        start += T

    # A rerun over a finished dataset unmarks it first: killed half-way, it is never taken as whole.
    (root / INFO_PATH).unlink(missing_ok=True)
    schema = arrow_schema(feats)
    written = set()
    for n, parts in enumerate(files):
        rel = DATA_PATH.format(chunk_index=n // chunks_size, file_index=n % chunks_size)
        table = pa.concat_tables([t.replace_schema_metadata(schema.metadata) for t in parts])
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        atomic_write(root / rel, _parquet_bytes(table))
        written.add(root / rel)
    for stale in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        if stale not in written:
            stale.unlink()

    _write_episodes(root / EPISODES_PATH.format(chunk_index=0, file_index=0), episodes)
    _write_tasks(root / TASKS_PATH, tasks)
    atomic_write(root / STATS_PATH, json.dumps(stats_json(_global_stats(feats, tables, infos)), indent=4) + "\n")
    info_dict: dict[str, Any] = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(episodes),
        "total_frames": start,
        "total_tasks": len(tasks),
        "chunks_size": chunks_size,
        "data_files_size_in_mb": data_files_size_in_mb,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": feats,
    }
    for key, value in (extra_info or {}).items():
        if key in info_dict:
            raise DatasetError(root / INFO_PATH, f"extra_info key {key!r} would override a DatasetInfo field")
        info_dict[key] = value
    atomic_write(root / INFO_PATH, json.dumps(info_dict, indent=4) + "\n")
    return info_dict


def _hf_meta(schema: pa.Schema) -> dict[bytes, bytes]:
    """The HF features JSON datasets infers for a plain Arrow schema (episodes parquet)."""

    def feature(t: pa.DataType) -> dict[str, Any]:
        if pa.types.is_list(t):
            return {"feature": feature(t.value_type), "_type": "List"}
        return {"dtype": "string" if pa.types.is_string(t) else np.dtype(t.to_pandas_dtype()).name, "_type": "Value"}

    return {b"huggingface": json.dumps({"info": {"features": {f.name: feature(f.type) for f in schema}}}).encode()}


def _write_episodes(path: Path, episodes: list[dict[str, Any]]) -> None:
    table = pa.Table.from_pylist(episodes)
    table = table.replace_schema_metadata(_hf_meta(table.schema))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, _parquet_bytes(table))


def _write_tasks(path: Path, tasks: Mapping[str, int]) -> None:
    # pandas' index-in-parquet convention, written without pandas: pd.read_parquet gives a frame
    # indexed by the task strings with one column task_index, as LeRobot reads it.
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("task", pa.string())], metadata={"pandas": json.dumps(pandas_meta)}
    )
    table = pa.table({"task_index": list(tasks.values()), "task": list(tasks)}, schema=schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, _parquet_bytes(table))
