"""Reading LeRobot v3.0 back bit-exactly (:class:`LeRobotReader`)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ...errors import DatasetError
from .features import CODEBASE_VERSION, INFO_PATH, TASKS_PATH, column_array, decode_png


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
                out[key] = column_array(part.column(key), ft)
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


def episode_files(root: Path) -> list[Path]:
    return sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))


def _read_episodes(root: Path) -> list[dict[str, Any]]:
    rows = [r for p in episode_files(root) for r in pq.read_table(p).to_pylist()]
    return sorted(rows, key=lambda r: r["episode_index"])
