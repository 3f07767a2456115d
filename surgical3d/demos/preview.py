"""The card (``README.md``) and the preview strip of a demonstration dataset: for a few
episodes, left-eye frames at evenly spaced times, one row per episode."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..dataset.layout import atomic_write
from ..dataset.lerobot import LeRobotReader


def episode_strip(frames: np.ndarray, n: int = 6, tile_width: int = 192) -> np.ndarray:
    """``n`` frames (T, H, W, 3) at evenly spaced times side by side, each ``tile_width`` wide."""
    import cv2

    T = len(frames)
    picks = np.unique(np.linspace(0, T - 1, min(n, T)).round().astype(int))
    h = round(frames.shape[1] * tile_width / frames.shape[2])
    tiles = [cv2.resize(frames[k], (tile_width, h), interpolation=cv2.INTER_AREA) for k in picks]
    tiles += [np.zeros_like(tiles[0])] * (n - len(tiles))
    return np.concatenate(tiles, axis=1)


def demo_preview(
    root: str | Path, episodes: list[int] | None = None, n_frames: int = 6, n_episodes: int = 4
) -> np.ndarray:
    """The preview image (RGB uint8): one strip per episode (default: the first ``n_episodes``)."""
    reader = LeRobotReader(root)
    picks = episodes if episodes is not None else list(range(min(n_episodes, len(reader.episodes))))
    rows = [episode_strip(reader.episode(i)["observation.images.left"], n_frames) for i in picks]
    return np.concatenate(rows, axis=0)


def write_demo_preview(
    root: str | Path, path: str | Path, episodes: list[int] | None = None, n_episodes: int = 4
) -> Path:
    """Write :func:`demo_preview` as a PNG (or a GIF of the first episode's frames when
    ``path`` ends in .gif); returns the path."""
    import cv2

    path = Path(path)
    if path.suffix.lower() == ".gif":
        from PIL import Image

        reader = LeRobotReader(root)
        frames = reader.episode((episodes or [0])[0])["observation.images.left"]
        images = [Image.fromarray(f) for f in frames]
        import io

        buf = io.BytesIO()
        fps = int(reader.fps)
        images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=1000 // fps, loop=0)
        return atomic_write(path, buf.getvalue())
    img = demo_preview(root, episodes, n_episodes=n_episodes)
    ok, png = cv2.imencode(".png", img[..., ::-1])
    assert ok
    return atomic_write(path, png.tobytes())


def card_text(manifest: dict[str, Any]) -> str:
    """The dataset card: what it is, how to load it, the success figures."""
    lines = [
        "---",
        "license: cc-by-4.0",
        "task_categories: [robotics]",
        "tags: [LeRobot, surgical3d, surgery, stereo, synthetic]",
        "configs:",
        "- config_name: default",
        "  data_files: data/*/*.parquet",
        "---",
        f"# surgical3d demonstrations: {manifest['task']}",
        "",
        "Scripted expert demonstrations rendered by surgical3d in randomised stereo endoscope scenes,",
        "in the LeRobot v3.0 layout (images as PNG inside the parquet). Actions are endoscope-centric",
        "relative actions (per arm: translation change in the left-camera frame, rotation change",
        "R_t^T R_{t+1} as intrinsic x-y-z Euler angles, absolute jaw angle in rad).",
        "",
        f"- episodes: {manifest['total_episodes']}, frames: {manifest['total_frames']}, fps: {manifest['fps']}",
        f"- expert success: {manifest['successes']}/{manifest['total_episodes']}",
    ]
    for region, v in manifest.get("success_by_region", {}).items():
        lines.append(f"  - {region}: {v['success']}/{v['episodes']}")
    lines += [
        "",
        "```python",
        "from surgical3d.dataset.lerobot import LeRobotReader",
        "ds = LeRobotReader('.')",
        "frames = ds.episode(0)",
        "```",
        "",
        "![preview](preview.png)",
        "",
    ]
    return "\n".join(lines)


def write_demo_card(root: str | Path, manifest: dict[str, Any]) -> Path:
    """Write ``README.md`` beside ``meta/``."""
    return atomic_write(Path(root) / "README.md", card_text(manifest))
