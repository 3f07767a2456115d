"""``validate`` and ``info`` for demonstration datasets: the LeRobot v3.0 layout
(:func:`surgical3d.dataset.lerobot.validate_lerobot`), the manifest against the files, and the
actions against the states they connect (a recorded action must carry each state to the next)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..dataset.layout import sha256_file
from ..dataset.lerobot import LeRobotReader, validate_lerobot
from . import actions as act

MANIFEST = "surgical3d.json"
#: float32 columns: a state decoded from the stored state and action agrees with the stored next
#: state to this (metres and the 6-D rotation's entries).
ACTION_TOLERANCE = 2e-5


def validate_demos(root: str | Path, max_episodes: int = 8) -> list[str]:
    """Problems of the demonstration dataset at ``root`` (empty: valid): the LeRobot layout, the
    manifest (totals, sha256 of every file), and for the first ``max_episodes`` episodes that
    every action a_t decodes state t into state t + 1."""
    root = Path(root)
    problems = validate_lerobot(root)
    mpath = root / MANIFEST
    try:
        manifest = json.loads(mpath.read_text())
    except OSError:
        return [*problems, f"{mpath}: missing manifest"]
    except ValueError as err:
        return [*problems, f"{mpath}: not JSON ({err})"]
    for rel, sha in sorted(manifest.get("files", {}).items()):
        p = root / rel
        if not p.is_file():
            problems.append(f"{p}: listed in the manifest but missing")
        elif sha256_file(p) != sha:
            problems.append(f"{p}: sha256 differs from the manifest")
    if problems:
        return problems
    reader = LeRobotReader(root)
    if manifest.get("total_frames") != reader.num_frames:
        problems.append(f"{mpath}: total_frames {manifest.get('total_frames')} != {reader.num_frames} rows")
    if manifest.get("total_episodes") != len(reader.episodes):
        problems.append(f"{mpath}: total_episodes {manifest.get('total_episodes')} != {len(reader.episodes)}")
    for e in range(min(max_episodes, len(reader.episodes))):
        ep = reader.episode(e)
        state = np.asarray(ep["observation.state"], np.float64)
        action = np.asarray(ep["action"], np.float64)
        E, _ = act.decode_state(state)
        n_arms = state.shape[1] // 10
        for t in range(len(state) - 1):
            E_next, jaw_next = act.decode_action(E[t].reshape(n_arms, 4, 4), action[t])
            pred = act.encode_state(E_next, jaw_next)
            gap = float(np.abs(pred - state[t + 1]).max())
            if gap > ACTION_TOLERANCE:
                problems.append(
                    f"{root}: episode {e} frame {t}: the action takes the state {gap:.3g} away from the next state"
                )
                break
    return problems


def demos_info(root: str | Path) -> str:
    """A summary: task, totals, expert success per region, episode lengths, image size."""
    root = Path(root)
    manifest = json.loads((root / MANIFEST).read_text())
    reader = LeRobotReader(root)
    lengths = [int(e["length"]) for e in reader.episodes]
    H, W, _ = reader.features["observation.images.left"]["shape"]
    lines = [
        f"{root}: LeRobot v3.0 demonstrations of {manifest['task']}",
        f"  episodes {len(lengths)}, frames {reader.num_frames}, fps {reader.fps}, images {W}x{H} per eye",
        f"  episode length min {min(lengths)} median {int(np.median(lengths))} max {max(lengths)}",
        f"  expert success {manifest['successes']}/{manifest['total_episodes']}",
    ]
    for region, v in manifest.get("success_by_region", {}).items():
        lines.append(f"    {region}: {v['success']}/{v['episodes']}")
    return "\n".join(lines)
