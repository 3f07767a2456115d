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

from .features import STATS_PATH
from .reader import LeRobotReader, is_lerobot_dataset
from .validate import validate_lerobot
from .writer import finalize_lerobot, staging_name, write_episode

__all__ = [
    "STATS_PATH",
    "LeRobotReader",
    "finalize_lerobot",
    "is_lerobot_dataset",
    "staging_name",
    "validate_lerobot",
    "write_episode",
]
