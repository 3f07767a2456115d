"""``generate_demos``: render episodes of a ``[demo]`` recipe into a LeRobot v3.0 dataset.

Each episode is rendered, encoded and written as one staging file (``.episodes/``) by whichever
worker drew it; a rerun skips the episodes already staged for the same recipe (resume per
episode, nothing lost on a crash). When all are staged, the v3.0 layout (data, meta, stats) is
written from them in index order, then the manifest ``surgical3d.json``, the card and the preview
strip. Every episode depends on (recipe, index) only, so 1 or N workers give the same bytes.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from ..dataset import (
    Encoding,
    EyeData,
    build_manifest,
    build_row,
    shard_name,
    write_card,
    write_manifest,
    write_preview,
    write_shard,
)
from ..dataset.layout import LOCK_FILE, DirLock, atomic_write, sha256_file
from ..dataset.lerobot import finalize_lerobot, is_lerobot_dataset, staging_name, write_episode
from ..errors import OptionError, RecipeError
from ..recipe import Recipe
from ..synth.records import instance_table
from . import actions as act
from .tasks import get_task

log = logging.getLogger(__name__)

STAGING_DIR = ".episodes"
SHARDS_DIR = "shards"  # --also-shards: the frames as a schema-v1 shard dataset
MANIFEST = "surgical3d.json"
CARD = "README.md"
PREVIEW = "preview.png"
ROBOT_TYPE = "surgical3d_psm"
IMAGE_KEYS = ("observation.images.left", "observation.images.right")


def check_demo_recipe(recipe: Recipe) -> None:
    """The checks a ``[demo]`` recipe needs beyond its own values: the section exists, the task
    is known, the scene has the instruments the task needs."""
    if recipe.demo is None:
        raise RecipeError(
            "demo", None, "the recipe has no [demo] section (see recipes/demo_*.toml)", recipe.path or None
        )
    try:
        task = get_task(recipe.demo.task)
    except RecipeError as err:
        raise (err.with_path(recipe.path) if recipe.path else err) from None
    from ..assets.instruments import TOOL_KINDS

    tools = sum(1 for a in recipe.scene.assets if a.kind in TOOL_KINDS and a.placement == "near_target")
    if tools < task.n_arms:
        raise RecipeError(
            "scene.assets",
            tools,
            f'task {task.name} needs {task.n_arms} instrument asset(s) with placement = "near_target"',
            recipe.path or None,
        )


def demo_features(recipe: Recipe, n_arms: int) -> dict[str, dict[str, Any]]:
    """The dataset's features (POLICY.md §4.7): images, state and action for policies; the
    camera, true poses, joints, object pose, phase and success outside ``observation.*`` and
    ``action`` (LeRobot ignores those keys)."""
    H, W = recipe.render.height, recipe.render.width
    img = {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]}
    return {
        "observation.images.left": dict(img),
        "observation.images.right": dict(img),
        "observation.state": {
            "dtype": "float32",
            "shape": [10 * n_arms],
            "names": list(act.state_names(n_arms)),
        },
        "action": {"dtype": "float32", "shape": [7 * n_arms], "names": list(act.action_names(n_arms))},
        "camera.K_left": {"dtype": "float32", "shape": [9], "names": None},
        "camera.K_right": {"dtype": "float32", "shape": [9], "names": None},
        "camera.cam2world_left": {"dtype": "float32", "shape": [16], "names": None},
        "camera.T_left_right": {"dtype": "float32", "shape": [16], "names": None},
        "privileged.tool_world": {"dtype": "float32", "shape": [16 * n_arms], "names": None},
        "privileged.joints": {"dtype": "float32", "shape": [7 * n_arms], "names": None},
        "privileged.object_world": {"dtype": "float32", "shape": [16], "names": None},
        "privileged.phase": {"dtype": "int64", "shape": [1], "names": None},
        "privileged.success": {"dtype": "bool", "shape": [1], "names": None},
    }


def episode_frames(result, n_arms: int) -> dict[str, np.ndarray]:
    """The frames of a rendered episode as feature arrays (T, ...)."""
    traj, sample = result.trajectory, result.episode.sample
    T = traj.steps
    f32 = np.float32
    return {
        "observation.images.left": np.stack(traj.left[:T]),
        "observation.images.right": np.stack(traj.right[:T]),
        "observation.state": traj.states()[:T].astype(f32),
        "action": traj.actions().astype(f32),
        "camera.K_left": np.repeat(sample.K_left.reshape(1, 9), T, 0).astype(f32),
        "camera.K_right": np.repeat(sample.K_right.reshape(1, 9), T, 0).astype(f32),
        "camera.cam2world_left": np.repeat(sample.cam2world_left.reshape(1, 16), T, 0).astype(f32),
        "camera.T_left_right": np.repeat(sample.T_left_right.reshape(1, 16), T, 0).astype(f32),
        "privileged.tool_world": np.stack(traj.tool_world[:T]).reshape(T, 16 * n_arms).astype(f32),
        "privileged.joints": np.stack(traj.joints[:T]).reshape(T, 7 * n_arms).astype(f32),
        "privileged.object_world": np.stack(traj.body[:T]).reshape(T, 16).astype(f32),
        "privileged.phase": np.array(traj.phase[:T], np.int64).reshape(T, 1),
        "privileged.success": np.array(traj.success[1 : T + 1], bool).reshape(T, 1),
    }


@dataclass(frozen=True)
class DemoSpec:
    """What a worker needs: the (frozen, picklable) recipe and the output folder."""

    recipe: Recipe
    out: str
    backend: str = "auto"
    single_thread_gl: bool = False
    also_shards: bool = False


_WORKER: dict[str, Any] = {}


def _worker(spec: DemoSpec):
    """This process's (recipe, StageRenderer), made on first use."""
    if _WORKER.get("spec") != spec:
        if spec.single_thread_gl:
            os.environ.setdefault("LP_NUM_THREADS", "1")
        from ..synth.render import StageRenderer, select_backend

        recipe = spec.recipe
        r = recipe.render
        os.environ["PYOPENGL_PLATFORM"] = select_backend(spec.backend if spec.backend != "auto" else r.backend)
        _WORKER.update(spec=spec, recipe=recipe, renderer=StageRenderer(r.width, r.height, backend=r.backend))
    return _WORKER["recipe"], _WORKER["renderer"]


def render_episode_task(spec: DemoSpec, index: int) -> dict[str, Any]:
    """Render, encode and stage episode ``index``; returns its manifest record."""
    from .render import EpisodeRenderer
    from .rollout import episode_params, run_episode

    recipe, renderer = _worker(spec)
    assert recipe.demo is not None
    task = get_task(recipe.demo.task)
    rows: list[dict[str, Any]] = []
    samples: list[Any] = []  # the episode's sample, known once run_episode makes the renderer

    def make_renderer(ep):
        samples.append(ep.sample)
        return EpisodeRenderer(renderer, ep.sample, ep.world)

    def keep_row(t: int, eyes: dict[str, Any], rgb: tuple[np.ndarray, np.ndarray]) -> None:
        rows.append(frame_row(recipe, samples[0], index, t, eyes, rgb))

    result = run_episode(recipe, index, renderer=make_renderer, on_render=keep_row if spec.also_shards else None)
    record = episode_params(result)
    staging = Path(spec.out) / STAGING_DIR
    staging.mkdir(parents=True, exist_ok=True)
    if spec.also_shards:
        # The rendered frames with their exact depth and ids, as schema-v1 rows (the last
        # rendered frame has no action but is a valid pair; all are kept).
        write_shard(rows, staging / f"{staging_name(index)}.shard.parquet")
    frames = episode_frames(result, task.n_arms)
    write_episode(staging, index, frames, demo_features(recipe, task.n_arms), task.description, recipe.demo.fps)
    record["recipe_sha256"] = recipe.sha256
    atomic_write(staging / f"{staging_name(index)}.json", json.dumps(record, sort_keys=True))
    return record


def frame_row(recipe: Recipe, sample, index: int, t: int, eyes: dict[str, Any], rgb) -> dict[str, Any]:
    """Frame ``t`` of episode ``index`` as a schema-v1 synthetic row (RGB with the effects,
    exact depth, ids, K and poses of both eyes)."""
    r = recipe.render
    views = [
        EyeData(rgb=img, K=e.K, cam2world=e.cam2world, depth_m=e.depth_m, instances=e.instances)
        for img, e in zip(rgb, (eyes["left"], eyes["right"]), strict=True)
    ]
    return build_row(
        sample_id=f"{sample.sample_id}-e{index:06d}-f{t:04d}",
        source="synthetic",
        scene_id=f"{sample.scene_id}-e{index:06d}",
        frame_index=t,
        left=views[0],
        right=views[1],
        baseline_m=float(np.linalg.norm(eyes["right"].cam2world[:3, 3] - eyes["left"].cam2world[:3, 3])),
        params={**sample.params, "episode": index, "frame": t},
        seed=r.seed,
        recipe_sha256=recipe.sha256,
        encoding=Encoding(r.image_format, r.jpeg_quality, r.png_compression, r.depth_scale),
    )


def finalize_shards(recipe: Recipe, out: Path, staging: Path, n: int) -> dict[str, Any]:
    """The staged per-episode shards as a shard dataset at ``out/shards`` (split ``train``):
    data, manifest, card and preview, readable by ``StereoPairs`` and ``surgical3d validate``."""
    shards = out / SHARDS_DIR
    (shards / "data").mkdir(parents=True, exist_ok=True)
    entries = []
    for i in range(n):
        src = staging / f"{staging_name(i)}.shard.parquet"
        name = shard_name("train", i, n)
        os.replace(src, shards / "data" / name)
        p = shards / "data" / name
        rows = pq.ParquetFile(p).metadata.num_rows
        entries.append(
            {
                "file": f"data/{name}",
                "split": "train",
                "rows": rows,
                "bytes": p.stat().st_size,
                "sha256": sha256_file(p),
                "first_index": i,  # episode indexes: one shard per episode
                "last_index": i,
            }
        )
    manifest = build_manifest(
        source="synthetic",
        recipe_sha256=recipe.sha256,
        recipe=recipe.display_text,
        entries=entries,
        width=recipe.render.width,
        height=recipe.render.height,
        depth_scale=recipe.render.depth_scale,
        instances=instance_table(recipe),
        recipe_overrides=list(recipe.overrides),
        extra={"demonstrations": "../surgical3d.json"},
    )
    write_preview(shards)
    write_card(shards, manifest)
    write_manifest(shards, manifest)
    return manifest


def _staged(staging: Path, index: int, sha: str, also_shards: bool = False) -> dict[str, Any] | None:
    """The record of an episode staged by an earlier run of the same recipe, else None."""
    meta, data = staging / f"{staging_name(index)}.json", staging / staging_name(index)
    if not (meta.is_file() and data.is_file()):
        return None
    if also_shards and not (staging / f"{staging_name(index)}.shard.parquet").is_file():
        return None
    try:
        rec = json.loads(meta.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("recipe_sha256") == sha else None


def generate_demos(
    recipe: Recipe,
    out: str | Path,
    episodes: int | None = None,
    workers: int = 1,
    overwrite: bool = False,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    also_shards: bool = False,
) -> dict[str, Any]:
    """Render ``episodes`` (default the recipe's ``demo.episodes``) episodes of ``recipe`` into
    the LeRobot v3.0 dataset at ``out``; returns the manifest. ``on_episode(record)`` is called
    as each episode is staged (progress). A finished dataset of another recipe needs
    ``overwrite``; an unfinished one of the same recipe resumes. ``also_shards`` also writes
    every frame, with its exact depth and poses, as schema-v1 rows under ``out/shards`` (a
    shard dataset for geometry finetuning)."""
    check_demo_recipe(recipe)
    assert recipe.demo is not None
    n = episodes if episodes is not None else recipe.demo.episodes
    if n < 1:
        raise OptionError("--episodes", n, "must be >= 1")
    if workers < 1:
        raise OptionError("--workers", workers, "must be >= 1")
    out = Path(out)
    task = get_task(recipe.demo.task)
    out.mkdir(parents=True, exist_ok=True)
    with DirLock(out / LOCK_FILE, timeout_s=0):
        manifest_path = out / MANIFEST
        if manifest_path.exists() or is_lerobot_dataset(out):
            old = _read_json(manifest_path)
            same = old.get("recipe_sha256") == recipe.sha256 and old.get("total_episodes") == n
            if same and not overwrite and (not also_shards or (out / SHARDS_DIR / "surgical3d.json").is_file()):
                return old
            if not overwrite:
                raise OptionError(
                    "--out", str(out), "holds a finished demonstration dataset of another recipe or size (--overwrite)"
                )
            for name in ("data", "meta", STAGING_DIR, SHARDS_DIR):
                shutil.rmtree(out / name, ignore_errors=True)
            for name in (MANIFEST, CARD, PREVIEW):
                (out / name).unlink(missing_ok=True)
        staging = out / STAGING_DIR
        staging.mkdir(exist_ok=True)
        records: dict[int, dict[str, Any]] = {}
        for i in range(n):
            rec = _staged(staging, i, recipe.sha256, also_shards)
            if rec is not None:
                records[i] = rec
        todo = [i for i in range(n) if i not in records]
        if records:
            log.info("resuming: %d of %d episodes already staged", len(records), n)
        spec = DemoSpec(recipe, str(out), recipe.render.backend, also_shards=also_shards)

        def done(rec: dict[str, Any]) -> None:
            records[int(rec["index"])] = rec
            if on_episode is not None:
                on_episode(rec)

        if todo:
            if workers == 1 or len(todo) == 1:
                for i in todo:
                    done(render_episode_task(spec, i))
            else:
                spec = DemoSpec(recipe, spec.out, spec.backend, single_thread_gl=True, also_shards=also_shards)
                with mp.get_context("spawn").Pool(min(workers, len(todo))) as pool:
                    jobs = [pool.apply_async(render_episode_task, (spec, i)) for i in todo]
                    for j in jobs:
                        done(j.get())
        # Stale staging files of episodes beyond n (an earlier, larger run) are not ours.
        for p in staging.glob("episode-*"):
            stem = p.name.split(".")[0]
            if stem.removeprefix("episode-").isdigit() and int(stem.removeprefix("episode-")) >= n:
                p.unlink()
        info = finalize_lerobot(
            out,
            demo_features(recipe, task.n_arms),
            recipe.demo.fps,
            ROBOT_TYPE,
            staging,
            extra_info={"surgical3d_task": task.name},
        )
        if also_shards:
            finalize_shards(recipe, out, staging, n)
        eps = [records[i] for i in range(n)]
        manifest = build_demo_manifest(recipe, out, info, eps)
        atomic_write(manifest_path, json.dumps(manifest, indent=1, sort_keys=True))
        from .preview import write_demo_card, write_demo_preview

        write_demo_preview(out, out / PREVIEW)
        write_demo_card(out, manifest)
        shutil.rmtree(staging, ignore_errors=True)
        return manifest


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def build_demo_manifest(recipe: Recipe, out: Path, info: dict[str, Any], episodes: list[dict]) -> dict[str, Any]:
    """The manifest: the recipe, totals, success per region, every episode's record, sha256 of
    every file of the dataset."""
    assert recipe.demo is not None
    files = sorted(p for p in out.rglob("*") if p.is_file() and p.parts[len(out.parts)] in ("data", "meta"))
    by_region: dict[str, list[int]] = {}
    for e in episodes:
        by_region.setdefault(str(e.get("region")), [0, 0])
        by_region[str(e.get("region"))][0] += int(bool(e["success"]))
        by_region[str(e.get("region"))][1] += 1
    return {
        "kind": "demonstrations",
        "format": "lerobot-v3.0",
        "task": recipe.demo.task,
        "recipe": recipe.display_text,
        "recipe_sha256": recipe.sha256,
        "seed": recipe.render.seed,
        "fps": recipe.demo.fps,
        "total_episodes": len(episodes),
        "total_frames": int(info["total_frames"]),
        "successes": sum(int(bool(e["success"])) for e in episodes),
        "success_by_region": {k: {"success": v[0], "episodes": v[1]} for k, v in sorted(by_region.items())},
        "episodes": [{k: v for k, v in e.items() if k != "recipe_sha256"} for e in episodes],
        "files": {str(p.relative_to(out)): sha256_file(p) for p in files},
    }
