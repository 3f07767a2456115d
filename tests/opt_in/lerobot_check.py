"""Opt-in check (not collected by pytest, never run in CI): load a surgical3d demonstration
dataset with LeRobot itself (docs/POLICY.md §5.6 A7). LeRobot 0.6.1 needs Python >= 3.12 and
pins torch < 2.12, numpy < 2.3, pandas < 3 and datasets < 5, so it cannot share surgical3d's
environment; make a separate one:

    python3.12 -m venv /tmp/lerobot-venv
    /tmp/lerobot-venv/bin/pip install "lerobot[dataset]==0.6.1"
    surgical3d demos --recipe demo_peg_pickup --episodes 3 --out /tmp/peg
    /tmp/lerobot-venv/bin/python tests/opt_in/lerobot_check.py /tmp/peg

It asserts: the dataset loads, its length is ``total_frames``, an item's action chunk has shape
(k, 7) and ``action_is_pad`` is True exactly past each episode's end, and the images decode to
the declared shape. Not run in this project's sessions (no such environment could be made
here); the format facts it relies on are in docs/POLICY.md §2.5.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(root: str, k: int = 20) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((Path(root) / "meta" / "info.json").read_text())
    fps = info["fps"]
    ds = LeRobotDataset("surgical3d/demo", root=root, delta_timestamps={"action": [i / fps for i in range(k)]})
    assert len(ds) == info["total_frames"], (len(ds), info["total_frames"])
    ends = {}
    for e in ds.meta.episodes:
        ends[int(e["episode_index"])] = (int(e["dataset_from_index"]), int(e["dataset_to_index"]))
    action_dim = info["features"]["action"]["shape"][0]
    H, W, C = info["features"]["observation.images.left"]["shape"]
    for g in (0, len(ds) // 2, len(ds) - 1):
        item = ds[g]
        assert tuple(item["action"].shape) == (k, action_dim), item["action"].shape
        _, hi = ends[int(item["episode_index"])]
        expected = [g + i >= hi for i in range(k)]
        assert item["action_is_pad"].tolist() == expected, (g, item["action_is_pad"].tolist())
        assert tuple(item["observation.images.left"].shape) == (C, H, W), item["observation.images.left"].shape
    print(f"{root}: LeRobot {ds.meta.info.get('codebase_version')} loads it: {len(ds)} frames, ok")


if __name__ == "__main__":
    main(sys.argv[1])
