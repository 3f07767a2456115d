"""LeRobot v3.0 constants, features (LeRobot, Hugging Face and Arrow forms), exact stats and
the PNG image cells, shared by the writer, the reader and the validator."""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ...errors import DatasetError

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
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def staging_name(episode_index: int) -> str:
    """The staging file name of one episode."""
    return f"episode-{episode_index:06d}.parquet"


# --------------------------------------------------------------------------- features


def feature_problem(name: str, ft: Any) -> str | None:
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
        problem = feature_problem(name, ft)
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
        return IMAGE_TYPE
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
    return ordered(stats)


def _qkey(q: float) -> str:
    return f"q{round(q * 100):02d}"


def ordered(stats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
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
    return ordered(stats)


def stats_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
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


def column_array(column: pa.ChunkedArray | pa.Array, ft: Mapping[str, Any]) -> np.ndarray:
    """A numeric column → (rows, *shape) array of the declared dtype."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    dtype = np.dtype(ft["dtype"])
    if list(ft["shape"]) == [1]:
        return arr.to_numpy(zero_copy_only=False).astype(dtype).reshape(-1, 1)
    values = arr.flatten().to_numpy(zero_copy_only=False).astype(dtype)
    return values.reshape(len(arr), *ft["shape"])
