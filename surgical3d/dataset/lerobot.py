"""The LeRobotDataset v3.0 format, written and read with pyarrow alone (no ``lerobot`` import).

Two phases, so parallel or resumed producers never share a file:

1. :func:`write_episode` — one staging parquet per episode, ``episode-{index:06d}.parquet``, holding
   its frames (images as PNG bytes) and, in the schema metadata, its task, fps, features and the
   per-episode stats. The same input gives the same bytes.
2. :func:`finalize_lerobot` — reads the staging episodes 0..N-1 and writes the v3.0 layout::

       meta/info.json  meta/stats.json  meta/tasks.parquet
       meta/episodes/chunk-000/file-000.parquet      one row per episode
       data/chunk-CCC/file-FFF.parquet               frames, rolling over at data_files_size_in_mb

The data parquet holds what Hugging Face ``datasets`` writes for the features LeRobot's
``get_hf_features_from_features`` gives: image → ``Image`` (struct<bytes, path>, PNG embedded),
shape (1,) → ``Value``, 1-D → fixed-length ``List``; the features JSON sits in the schema metadata
under ``huggingface``. Only ``image`` and numeric 1-D features are supported (no video, string or
N-D arrays).

Stats (min, max, mean, std, count, q01, q10, q50, q90, q99): numeric features per dimension, images
per channel shaped (3, 1, 1) in [0, 1] (uint8 / 255); ``count`` is the number of frames. Unlike
LeRobot (histogram quantiles on sampled frames, global stats aggregated from episode stats), every
value here is exact over all frames: quantiles are numpy's default (linear) ``np.quantile``; the
image ones come from exact per-channel 256-bin histograms kept in the staging files, so finalize
never decodes an image.

:class:`LeRobotReader` reads it back bit-exactly; :func:`validate_lerobot` lists the problems.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import DatasetError
from .codec import encode_rgb
from .layout import atomic_write

CODEBASE_VERSION = "v3.0"
DEFAULT_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_KEYS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_FILES_SIZE_IN_MB = 200
STAGING_PATTERN = re.compile(r"episode-(\d{6})\.parquet")
STAGING_KEY = b"surgical3d.lerobot"
PNG_COMPRESSION = 1
STATS_TOLERANCE = 1e-6
_NUMERIC = (
    "bool",
    "uint8",
    "uint16",
    "uint32",
    "uint64",
    "int8",
    "int16",
    "int32",
    "int64",
    "float16",
    "float32",
    "float64",
)
_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def staging_name(episode_index: int) -> str:
    """The staging file name of one episode."""
    return f"episode-{episode_index:06d}.parquet"


# --------------------------------------------------------------------------- features


def _feature_problem(name: str, ft: Any) -> str | None:
    """Why one feature entry is unsupported, or None."""
    if "/" in name:
        return f"feature {name!r}: feature names must not contain '/'"
    if not isinstance(ft, Mapping) or "dtype" not in ft or "shape" not in ft:
        return f"feature {name!r}: must be a dict with 'dtype', 'shape' and 'names'"
    shape = list(ft["shape"]) if isinstance(ft["shape"], list | tuple) else None
    if shape is None or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shape):
        return f"feature {name!r}: shape {ft['shape']!r} must be a list of positive ints"
    if ft["dtype"] == "image":
        if len(shape) != 3 or shape[2] != 3:
            return f"feature {name!r}: image shape {shape} must be [height, width, 3]"
    elif ft["dtype"] in _NUMERIC:
        if len(shape) != 1:
            return f"feature {name!r}: shape {shape} must be 1-D (N-D arrays are not supported)"
    else:
        return f"feature {name!r}: dtype {ft['dtype']!r} is not supported (image or one of {', '.join(_NUMERIC)})"
    return None


def lerobot_features(features: Mapping[str, Any], where: str | Path = "features") -> dict[str, dict[str, Any]]:
    """The full features dict: the user features (shapes as lists, names default None) followed
    by the 5 default ones. Raises DatasetError naming ``where`` for an unsupported entry."""
    out: dict[str, dict[str, Any]] = {}
    for name, ft in features.items():
        problem = _feature_problem(name, ft)
        if problem:
            raise DatasetError(where, problem)
        entry = {"dtype": ft["dtype"], "shape": [int(s) for s in ft["shape"]], "names": ft.get("names")}
        entry.update({k: v for k, v in ft.items() if k not in entry})
        if name in DEFAULT_FEATURES and entry != DEFAULT_FEATURES[name]:
            raise DatasetError(where, f"feature {name!r}: must be {DEFAULT_FEATURES[name]} (a default feature)")
        out[name] = entry
    for name, ft in DEFAULT_FEATURES.items():
        out.setdefault(name, dict(ft))
    return {**{k: v for k, v in out.items() if k not in DEFAULT_FEATURES}, **{k: out[k] for k in DEFAULT_FEATURES}}


def hf_features(features: Mapping[str, Any]) -> dict[str, Any]:
    """The Hugging Face ``datasets`` features JSON for ``features`` (LeRobot's
    ``get_hf_features_from_features`` mapping, as datasets >= 4 serialises it)."""
    out: dict[str, Any] = {}
    for name, ft in features.items():
        if ft["dtype"] == "image":
            out[name] = {"_type": "Image"}
        elif list(ft["shape"]) == [1]:
            out[name] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            out[name] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0], "_type": "List"}
    return out


def _arrow_type(ft: Mapping[str, Any]) -> pa.DataType:
    if ft["dtype"] == "image":
        return _IMAGE_TYPE
    value = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    return value if list(ft["shape"]) == [1] else pa.list_(value, ft["shape"][0])


def arrow_schema(features: Mapping[str, Any]) -> pa.Schema:
    """The data parquet schema, with the HF features JSON under the ``huggingface`` key."""
    meta = {"huggingface": json.dumps({"info": {"features": hf_features(features)}})}
    return pa.schema([(name, _arrow_type(ft)) for name, ft in features.items()], metadata=meta)


# --------------------------------------------------------------------------- stats


def _quantile_from_hist(counts: np.ndarray, q: float) -> float:
    """np.quantile(values, q) (linear method) of the integer values whose histogram is ``counts``."""
    n = int(counts.sum())
    h = q * (n - 1)
    lo = int(np.floor(h))
    cum = np.cumsum(counts)
    v_lo = int(np.searchsorted(cum, lo, side="right"))
    v_hi = int(np.searchsorted(cum, min(lo + 1, n - 1), side="right"))
    return float(v_lo + (h - lo) * (v_hi - v_lo))


def image_hist(images: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 → (3, 256) int64 per-channel value counts."""
    return np.stack([np.bincount(images[..., c].ravel(), minlength=256) for c in range(3)]).astype(np.int64)


def stats_from_hist(hist: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """Exact per-channel stats of images in [0, 1] from their (3, 256) histogram, each (3, 1, 1)."""
    values = np.arange(256, dtype=np.float64)
    out: dict[str, list[float]] = {k: [] for k in STAT_KEYS if k != "count"}
    for counts in hist:
        n = counts.sum()
        mean = float((counts * values).sum() / n)
        out["min"].append(float(np.flatnonzero(counts)[0]) / 255.0)
        out["max"].append(float(np.flatnonzero(counts)[-1]) / 255.0)
        out["mean"].append(mean / 255.0)
        out["std"].append(float(np.sqrt((counts * (values - mean) ** 2).sum() / n)) / 255.0)
        for q in DEFAULT_QUANTILES:
            out[_qkey(q)].append(_quantile_from_hist(counts, q) / 255.0)
    stats = {k: np.asarray(v, dtype=np.float64).reshape(3, 1, 1) for k, v in out.items()}
    stats["count"] = np.array([frames], dtype=np.int64)
    return _ordered(stats)


def _qkey(q: float) -> str:
    return f"q{round(q * 100):02d}"


def _ordered(stats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: stats[k] for k in STAT_KEYS}


def numeric_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Exact per-dimension stats of (T, D) values, computed in float64, each (D,)."""
    x = values.astype(np.float64).reshape(len(values), -1)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([len(x)], dtype=np.int64),
    }
    for q in DEFAULT_QUANTILES:
        stats[_qkey(q)] = np.quantile(x, q, axis=0)
    return _ordered(stats)


def _stats_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


# --------------------------------------------------------------------------- images


def decode_png(data: bytes | None, shape: list[int]) -> np.ndarray | None:
    """PNG/JPEG bytes → RGB (H, W, 3) uint8, or None when they do not decode to ``shape``."""
    import cv2

    if not data:
        return None
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if bgr is None or bgr.dtype != np.uint8 or bgr.shape != tuple(shape):
        return None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _column_array(column: pa.ChunkedArray | pa.Array, ft: Mapping[str, Any]) -> np.ndarray:
    """A numeric column → (rows, *shape) array of the declared dtype."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    dtype = np.dtype(ft["dtype"])
    if list(ft["shape"]) == [1]:
        return arr.to_numpy(zero_copy_only=False).astype(dtype).reshape(-1, 1)
    values = arr.flatten().to_numpy(zero_copy_only=False).astype(dtype)
    return values.reshape(len(arr), *ft["shape"])


# --------------------------------------------------------------------------- staging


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
            columns[key] = pa.array(cells, type=_IMAGE_TYPE)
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
    info["stats"] = _stats_json(stats)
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
            out[key] = numeric_stats(np.concatenate([_column_array(t.column(key), ft) for t in tables]))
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
            info["stats"][key] = _stats_json({key: numeric_stats(values.reshape(T, 1))})[key]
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
    atomic_write(root / STATS_PATH, json.dumps(_stats_json(_global_stats(feats, tables, infos)), indent=4) + "\n")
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


# --------------------------------------------------------------------------- reader


def is_lerobot_dataset(root: str | Path) -> bool:
    """Whether ``root/meta/info.json`` exists and declares codebase_version "v3.0"."""
    try:
        info = json.loads((Path(root) / INFO_PATH).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and info.get("codebase_version") == CODEBASE_VERSION


class LeRobotReader:
    """Reads a v3.0 dataset written by :func:`finalize_lerobot` (or LeRobot with ``use_videos=False``).

    Arrays come back as written: each feature (T, *shape) of its dtype, images RGB (T, H, W, 3) uint8.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / INFO_PATH
        if not is_lerobot_dataset(self.root):
            raise DatasetError(
                path, f"not a LeRobot {CODEBASE_VERSION} dataset (missing, unreadable or another version)"
            )
        self.info: dict[str, Any] = json.loads(path.read_text())
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.fps: int = int(self.info["fps"])
        self.episodes: list[dict[str, Any]] = _read_episodes(self.root)
        tasks = pq.read_table(self.root / TASKS_PATH).to_pydict()
        self.tasks: list[str] = [t for _, t in sorted(zip(tasks["task_index"], tasks["task"]))]
        self._from = np.array([e["dataset_from_index"] for e in self.episodes], dtype=np.int64)
        self._tables: dict[tuple[int, int], tuple[pa.Table, int]] = {}

    @property
    def num_frames(self) -> int:
        """Number of frames (rows) in the dataset."""
        return int(self.episodes[-1]["dataset_to_index"]) if self.episodes else 0

    def _table(self, ep: Mapping[str, Any]) -> tuple[pa.Table, int]:
        """The data table holding episode ``ep`` and the global index of its first row."""
        key = (int(ep["data/chunk_index"]), int(ep["data/file_index"]))
        if key not in self._tables:
            path = self.root / self.info["data_path"].format(chunk_index=key[0], file_index=key[1])
            try:
                table = pq.read_table(path)
            except (OSError, pa.ArrowException) as err:
                raise DatasetError(path, f"unreadable data file ({type(err).__name__})") from err
            first = min(
                int(e["dataset_from_index"])
                for e in self.episodes
                if (e["data/chunk_index"], e["data/file_index"]) == key
            )
            self._tables[key] = (table, first)
        return self._tables[key]

    def _rows(
        self, ep: Mapping[str, Any], start: int, stop: int, keys: list[str] | None = None
    ) -> dict[str, np.ndarray]:
        table, first = self._table(ep)
        part = table.slice(start - first, stop - start)
        out: dict[str, np.ndarray] = {}
        for key in keys or list(self.features):
            ft = self.features[key]
            if ft["dtype"] == "image":
                imgs = []
                for r, cell in enumerate(part.column(key).to_pylist()):
                    img = decode_png(cell and cell.get("bytes"), ft["shape"])
                    if img is None:
                        raise DatasetError(
                            self.root / INFO_PATH, f"{key!r} of frame {start + r} does not decode to {ft['shape']}"
                        )
                    imgs.append(img)
                out[key] = np.stack(imgs) if imgs else np.zeros((0, *ft["shape"]), np.uint8)
            else:
                out[key] = _column_array(part.column(key), ft)
        return out

    def _episode_of(self, global_index: int) -> dict[str, Any]:
        if not 0 <= global_index < self.num_frames:
            raise IndexError(f"frame {global_index} out of range 0..{self.num_frames - 1}")
        return self.episodes[int(np.searchsorted(self._from, global_index, side="right")) - 1]

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Every feature of episode ``i`` as a (T, *shape) array."""
        ep = self.episodes[i]
        return self._rows(ep, int(ep["dataset_from_index"]), int(ep["dataset_to_index"]))

    def frame(self, global_index: int) -> dict[str, np.ndarray]:
        """Every feature of one frame as a ``shape`` array (shape (1,) features as (1,))."""
        rows = self._rows(self._episode_of(global_index), global_index, global_index + 1)
        return {k: v[0] for k, v in rows.items()}

    def chunk(self, global_index: int, key: str = "action", *, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``key`` at frames global_index .. global_index + k - 1 as (k, dim), and is_pad (k,):
        past the episode end the last frame's value is repeated and is_pad is True (LeRobot's
        ``delta_timestamps`` padding)."""
        ep = self._episode_of(global_index)
        stop = int(ep["dataset_to_index"])
        wanted = np.arange(global_index, global_index + k)
        is_pad = wanted >= stop
        values = self._rows(ep, global_index, min(global_index + k, stop), [key])[key]
        return values[np.minimum(wanted, stop - 1) - global_index], is_pad


def _episode_files(root: Path) -> list[Path]:
    return sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))


def _read_episodes(root: Path) -> list[dict[str, Any]]:
    rows = [r for p in _episode_files(root) for r in pq.read_table(p).to_pylist()]
    return sorted(rows, key=lambda r: r["episode_index"])


# --------------------------------------------------------------------------- validate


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
            problem = _feature_problem(name, ft)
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
        files = _episode_files(self.root)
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
        schema = arrow_schema(feats) if all(_feature_problem(n, f) is None for n, f in feats.items()) else None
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
                out[key] = _column_array(table.column(key), ft)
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
    if t.equals(_IMAGE_TYPE):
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
    return _ordered(stats)
