"""``render_dataset``: recipe → samples → USD stages → renders → shards → manifest, card, preview.

Work is planned as shards (a split's samples in index order, ``samples_per_shard`` each); a
shard is the unit of parallelism (``workers``), of cluster sharding (``shard=(I, N)`` renders
global shards k with k % N == I) and of resumption: a rerun keeps every complete shard whose
rows are the planned ones and renders the rest.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing as mp
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import SCHEMA_VERSION, shards
from .compose import build_stage, draw_sample, instance_table, sample_id
from .effects import apply_effects
from .errors import DatasetError, ShardError
from .recipe import Recipe, loads_recipe

log = logging.getLogger(__name__)

MANIFEST = "surgical3d.json"
RUN_FILE = ".surgical3d-run.json"


@dataclass(frozen=True)
class ShardPlan:
    """One shard to write: its split, number within the split, and sample indices."""

    split: str
    number: int
    of: int
    indices: tuple[int, ...]

    @property
    def filename(self) -> str:
        return f"{self.split}-{self.number:05d}-of-{self.of:05d}.parquet"


def split_counts(n: int, fractions: dict[str, float]) -> dict[str, int]:
    """Samples per split: largest-remainder rounding of ``fractions`` × n (sums to n)."""
    total = sum(fractions.values())
    raw = {k: n * v / total for k, v in fractions.items()}
    counts = {k: math.floor(v) for k, v in raw.items()}
    for k in sorted(raw, key=lambda k: (counts[k] - raw[k], list(raw).index(k)))[: n - sum(counts.values())]:
        counts[k] += 1
    return counts


def plan_shards(recipe: Recipe) -> list[ShardPlan]:
    """Every shard of the dataset, in a fixed order. Splits take contiguous index ranges in
    recipe order, so each scene (one per sample) lands in exactly one split."""
    r = recipe.render
    plans, start = [], 0
    for split, count in split_counts(r.num_samples, r.splits).items():
        idx = list(range(start, start + count))
        start += count
        n = math.ceil(count / r.samples_per_shard)
        for i in range(n):
            chunk = tuple(idx[i * r.samples_per_shard:(i + 1) * r.samples_per_shard])
            plans.append(ShardPlan(split, i, n, chunk))
    return plans


# --------------------------------------------------------------------------------------------
# Rendering one sample / one shard


def render_row(recipe: Recipe, index: int, renderer, work_dir: Path, keep_usd: Path | None = None) -> dict[str, Any]:
    """Draw, compose, render and encode sample ``index`` as one shard row."""
    r = recipe.render
    sample = draw_sample(recipe, index)
    if keep_usd is not None:
        stage_path = keep_usd / f"{sample.sample_id}.usda"
        stage = build_stage(sample, keep_usd / "textures", stage_path=stage_path)
        stage.GetRootLayer().Save()
    else:
        stage = build_stage(sample, work_dir)
    eyes = renderer.render_stage(stage)
    for p in work_dir.glob(f"{sample.sample_id}_*"):
        p.unlink()
    row: dict[str, Any] = {
        "sample_id": sample.sample_id,
        "source": "synthetic",
        "scene_id": sample.scene_id,
        "frame_index": 0,
        "width": r.width,
        "height": r.height,
        "depth_scale": r.depth_scale,
        "confidence_scale": None,
        "seed": r.seed,
        "recipe_sha256": recipe.sha256,
        "labeler": None,
        "source_video": None,
    }
    for k, eye in enumerate(("left", "right")):
        e = eyes[eye]
        rgb = apply_effects(e.rgb, e.K, sample.effects, k)
        row[f"{eye}_image"] = shards.image_cell(
            shards.encode_rgb(rgb, r.image_format, r.jpeg_quality, r.png_compression),
            f"{sample.sample_id}_{eye}.{'png' if r.image_format == 'png' else 'jpg'}")
        row[f"{eye}_depth"] = shards.image_cell(
            shards.encode_u16(shards.quantize_depth(e.depth_m, r.depth_scale), r.png_compression),
            f"{sample.sample_id}_{eye}_depth.png")
        row[f"{eye}_instances"] = shards.image_cell(shards.encode_u16(e.instances, r.png_compression),
                                                    f"{sample.sample_id}_{eye}_instances.png")
        row[f"{eye}_confidence"] = None
        row[f"{eye}_K"] = [float(x) for x in e.K.ravel()]
        row[f"{eye}_cam2world"] = [float(x) for x in e.cam2world.ravel()]
    row["baseline_m"] = float(np.linalg.norm(eyes["right"].cam2world[:3, 3] - eyes["left"].cam2world[:3, 3]))
    row["params"] = json.dumps(sample.params, sort_keys=True)
    return row


_WORKER: dict[str, Any] = {}


def _worker_init(recipe_text: str, recipe_path: str, backend: str, single_thread_gl: bool) -> None:
    if single_thread_gl:
        # llvmpipe's own threads fight the other worker processes for the cores.
        os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ["PYOPENGL_PLATFORM"] = backend
    from .render import StageRenderer, select_backend

    select_backend(backend)
    recipe = loads_recipe(recipe_text, recipe_path)
    _WORKER["recipe"] = recipe
    _WORKER["renderer"] = StageRenderer(recipe.render.width, recipe.render.height, backend=backend)


def _render_shard(plan: ShardPlan, data_dir: str, keep_usd: str | None) -> dict[str, Any]:
    recipe, renderer = _WORKER["recipe"], _WORKER["renderer"]
    with tempfile.TemporaryDirectory(prefix="surgical3d-") as tmp:
        rows = [render_row(recipe, i, renderer, Path(tmp), Path(keep_usd) if keep_usd else None)
                for i in plan.indices]
    entry = shards.write_shard(rows, Path(data_dir) / plan.filename)
    entry["split"] = plan.split
    return entry


# --------------------------------------------------------------------------------------------
# Dataset directory


def _check_out_dir(out: Path, recipe: Recipe, overwrite: bool) -> None:
    """Refuse a directory holding another recipe's dataset; ``overwrite`` clears our files."""
    ours = [out / MANIFEST, out / RUN_FILE, out / "data", out / "README.md", out / "preview.png", out / "usd"]
    if overwrite:
        for p in ours:
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        return
    for name in (RUN_FILE, MANIFEST):
        f = out / name
        if f.exists():
            try:
                other = json.loads(f.read_text()).get("recipe_sha256")
            except (OSError, json.JSONDecodeError) as err:
                raise DatasetError(f, f"unreadable ({err}); use --overwrite to start again") from err
            if other != recipe.sha256:
                raise DatasetError(out, f"holds another recipe's dataset (recipe_sha256 {str(other)[:12]}…, "
                                        f"this recipe {recipe.sha256[:12]}…); use --overwrite or another --out")
    if not (out / RUN_FILE).exists() and any((out / "data").glob("*.parquet")):
        raise DatasetError(out, "holds shards of an unknown dataset; use --overwrite or another --out")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_temporaries(data_dir: Path) -> None:
    """Delete half-written shards left by killed runs (``.NAME.PID.tmp`` whose PID is gone)."""
    for tmp in data_dir.glob(".*.tmp"):
        try:
            pid = int(tmp.name.rsplit(".", 2)[-2])
        except ValueError:
            pid = -1
        if pid <= 0 or not _pid_alive(pid):
            tmp.unlink(missing_ok=True)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _shard_is_complete(path: Path, plan: ShardPlan, recipe: Recipe) -> bool:
    """Whether ``path`` is a readable shard holding exactly the planned samples of this recipe."""
    import pyarrow.parquet as pq

    if not path.exists():
        return False
    try:
        t = pq.read_table(path, columns=["sample_id", "recipe_sha256"])
    except Exception as err:  # any damage means: render it again
        log.warning("%s: unreadable (%s); rendering it again", path, err)
        return False
    expected = [sample_id(recipe, i) for i in plan.indices]
    ok = t.column("sample_id").to_pylist() == expected and set(t.column("recipe_sha256").to_pylist()) == {
        recipe.sha256}
    if not ok:
        log.warning("%s: holds other rows than planned; rendering it again", path)
    return ok


def render_dataset(
    recipe: Recipe,
    out: str | Path,
    *,
    workers: int = 1,
    shard: tuple[int, int] | None = None,
    overwrite: bool = False,
    keep_usd: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Render ``recipe`` into ``out`` (resuming), and finalise the manifest, card and preview
    once every shard exists. Returns {rendered, skipped, total, finalized}.

    ``shard=(I, N)`` renders only global shards k with k % N == I (cluster array jobs);
    ``progress(n, total)`` is called once the directory is checked (n = samples already done)
    and after each shard (n = the samples it held); ``total`` is this run's sample count.
    """
    from .render import select_backend

    out = Path(out)
    if workers < 1:
        raise DatasetError(out, f"--workers must be >= 1, got {workers}")
    if shard is not None and not (shard[1] >= 1 and 0 <= shard[0] < shard[1]):
        raise DatasetError(out, f"--shard must be I/N with 0 <= I < N, got {shard[0]}/{shard[1]}")
    out.mkdir(parents=True, exist_ok=True)
    _check_out_dir(out, recipe, overwrite)
    data_dir = out / "data"
    data_dir.mkdir(exist_ok=True)
    if not (out / RUN_FILE).exists():
        _atomic_write(out / RUN_FILE, json.dumps({"recipe_sha256": recipe.sha256, "recipe": recipe.text}))
    _remove_stale_temporaries(data_dir)

    plans = plan_shards(recipe)
    mine = [p for k, p in enumerate(plans) if shard is None or k % shard[1] == shard[0]]
    todo = [p for p in mine if not _shard_is_complete(data_dir / p.filename, p, recipe)]
    skipped = len(mine) - len(todo)
    if skipped:
        log.info("resuming: %d of %d shards already complete", skipped, len(mine))
    total = sum(len(p.indices) for p in mine)
    if progress:
        progress(total - sum(len(p.indices) for p in todo), total)
    usd_dir = out / "usd" if keep_usd else None
    if usd_dir:
        usd_dir.mkdir(exist_ok=True)
    backend = select_backend(recipe.render.backend)
    init = (recipe.text, recipe.path, backend, workers > 1)
    if todo and (workers == 1 or len(todo) == 1):
        _worker_init(*init[:3], False)
        try:
            for p in todo:
                _render_shard(p, str(data_dir), str(usd_dir) if usd_dir else None)
                if progress:
                    progress(len(p.indices), total)
        finally:
            _WORKER.pop("renderer").close()
    elif todo:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(todo)), initializer=_worker_init, initargs=init) as pool:
            jobs = [pool.apply_async(_render_shard, (p, str(data_dir), str(usd_dir) if usd_dir else None))
                    for p in todo]
            for p, j in zip(todo, jobs, strict=True):
                j.get()
                if progress:
                    progress(len(p.indices), total)
    finalized = False
    if all((data_dir / p.filename).exists() for p in plans):
        finalize(out, recipe, plans)
        finalized = True
    else:
        missing = sum(not (data_dir / p.filename).exists() for p in plans)
        log.info("%d shards still missing; the manifest is written by the run that completes them", missing)
    return {"rendered": len(todo), "skipped": skipped, "total": len(plans), "finalized": finalized}


def finalize(out: Path, recipe: Recipe, plans: list[ShardPlan] | None = None) -> dict[str, Any]:
    """Write the manifest (per-shard rows / bytes / sha256), dataset card and preview."""
    import pyarrow.parquet as pq

    from .card import write_card, write_preview

    plans = plans or plan_shards(recipe)
    entries = []
    for p in plans:
        path = out / "data" / p.filename
        try:
            rows = pq.ParquetFile(path).metadata.num_rows
        except Exception as err:
            raise ShardError(path, f"unreadable Parquet: {err}") from err
        entries.append({"file": f"data/{p.filename}", "split": p.split, "rows": rows,
                        "bytes": path.stat().st_size, "sha256": shards.sha256_file(path),
                        "first_index": p.indices[0], "last_index": p.indices[-1]})
    splits: dict[str, dict[str, int]] = {}
    for e in entries:
        s = splits.setdefault(e["split"], {"rows": 0, "shards": 0})
        s["rows"] += e["rows"]
        s["shards"] += 1
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "created_by": shards.created_by(),
        "source": "synthetic",
        "recipe_sha256": recipe.sha256,
        "recipe": recipe.text,
        "num_rows": sum(e["rows"] for e in entries),
        "width": recipe.render.width,
        "height": recipe.render.height,
        "depth_scale": recipe.render.depth_scale,
        "splits": splits,
        "shards": entries,
        "instances": instance_table(recipe),
        "conventions": {
            "units": "metres",
            "camera_frame": "OpenCV (x right, y down, z forward); pixel centres at integer coordinates",
            "depth": "z-depth; metres = value * depth_scale; 0 = no surface",
            "pose": "cam2world, 4x4 row-major",
            "pts3d": "both views in the left camera frame",
        },
    }
    _atomic_write(out / MANIFEST, json.dumps(manifest, indent=2))
    write_preview(out, out / "preview.png")
    write_card(out, manifest)
    return manifest
