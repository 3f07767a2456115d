"""A render worker: one process's renderer and the frozen recipe, turning shard plans into shards.

Executors (:mod:`.executors`) hand a :class:`WorkerSpec` (the frozen :class:`Recipe`, never its
text: nothing is re-parsed or re-validated in a worker) and :class:`ShardPlan` objects to
:meth:`RenderWorker.for_process`, which keeps one worker per process between tasks.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..dataset import (
    CARD,
    DATA_DIR,
    MANIFEST,
    PARTS_DIR,
    PREVIEW,
    RUN_FILE,
    Encoding,
    EyeData,
    atomic_write,
    build_row,
    write_shard,
)
from ..recipe import Recipe
from .effects import apply_effects_to_eye
from .plan import ShardPlan, manifest_entry
from .records import Sample
from .render import EyeRender, StageRenderer, select_backend
from .sampling import draw_sample
from .usd_write import build_stage


@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker process needs: the recipe, the GL backend, where shards go."""

    recipe: Recipe
    backend: str  # egl | osmesa (already chosen by the driver)
    data_dir: str
    usd_dir: str | None = None  # keep each sample's stage here (``--keep-usd``)
    single_thread_gl: bool = False  # llvmpipe with one thread (several workers share the cores)


#: The test hook's environment variable: ``<file>-<point>[:<n>]`` (see :func:`kill_point`).
KILL_ENV = "SURGICAL3D_TEST_KILL_AT"
#: The files a render writes, in the order it writes them, and the points of each write.
KILL_FILES = ("run", "shard", "fragment", "preview", "card", "manifest")
KILL_POINTS = ("before", "partial", "whole", "after")
_kill_counts: dict[str, int] = {}
_kill_hooked = False


def _kill_target() -> tuple[str, int] | None:
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return None
    stage, _, n = spec.partition(":")
    return stage, int(n or 1)


def _file_kind(dst: Path) -> str | None:
    """Which of :data:`KILL_FILES` a rename into ``dst`` completes, if any."""
    names = {RUN_FILE: "run", PREVIEW: "preview", CARD: "card", MANIFEST: "manifest"}
    if dst.name in names:
        return names[dst.name]
    if dst.parent.name == PARTS_DIR and dst.name.endswith(".json"):
        return "fragment"
    if dst.parent.name == DATA_DIR and dst.suffix == ".parquet":
        return "shard"
    return None


def _reach(stage: str, tmp: Path | None = None) -> None:
    target = _kill_target()
    if target is None:
        return
    _kill_counts[stage] = _kill_counts.get(stage, 0) + 1
    if (stage, _kill_counts[stage]) != target:
        return
    if tmp is not None and stage.endswith("-partial"):
        os.truncate(tmp, os.stat(tmp).st_size // 2)  # what a kill in the middle of the write leaves
    os.kill(os.getpid(), signal.SIGKILL)


def _on_audit(event: str, args: tuple[Any, ...]) -> None:
    # Every write of a dataset file ends in os.replace(temporary, file): the "os.rename" event.
    if event != "os.rename":
        return
    kind = _file_kind(Path(os.fsdecode(args[1])))
    if kind is not None:
        tmp = Path(os.fsdecode(args[0]))
        _reach(f"{kind}-partial", tmp)
        _reach(f"{kind}-whole", tmp)


def kill_point(stage: str) -> None:
    """Test hook, no effect unless the environment sets ``SURGICAL3D_TEST_KILL_AT``.

    ``SURGICAL3D_TEST_KILL_AT=<file>-<point>[:<n>]`` SIGKILLs this process the ``n``-th time
    (default 1, counted per process) it reaches that point of writing a dataset file, so the
    crash-safety tests can hit every write stage of a render. ``<file>`` is one of
    :data:`KILL_FILES` (the run file, a shard, a shard's manifest fragment, the preview, the
    card, the manifest); ``<point>`` is ``before`` (the write starts), ``partial`` (its
    temporary half written), ``whole`` (its temporary complete, not yet renamed) or ``after``
    (the file in place). The render calls this with the ``before`` and ``after`` stages; the
    first call installs an audit hook (:func:`sys.addaudithook`) that catches the rename ending
    each write, for the ``partial`` and ``whole`` points inside :mod:`surgical3d.dataset`."""
    global _kill_hooked
    if _kill_target() is None:
        return
    if not _kill_hooked:
        sys.addaudithook(_on_audit)
        _kill_hooked = True
    _reach(stage)


def render_sample(
    recipe: Recipe, index: int, renderer: StageRenderer, work_dir: Path, keep_usd: Path | None = None
) -> tuple[Sample, dict[str, EyeRender]]:
    """Draw, compose and render sample ``index``: returns (sample, {eye: EyeRender})."""
    sample = draw_sample(recipe, index)
    if keep_usd is not None:
        stage = build_stage(sample, keep_usd / "textures", stage_path=keep_usd / f"{sample.sample_id}.usda")
        stage.GetRootLayer().Save()
        return sample, renderer.render_stage(stage)
    textures: dict[str, np.ndarray] = {}  # rendered from memory: no texture files
    stage = build_stage(sample, work_dir, textures=textures)
    return sample, renderer.render_stage(stage, textures)


def synthetic_row(recipe: Recipe, sample: Sample, eyes: dict[str, EyeRender]) -> dict[str, Any]:
    """Apply the RGB effects and encode one rendered sample as a shard row."""
    r = recipe.render
    views = [
        EyeData(
            rgb=apply_effects_to_eye(e, sample.effects, k),
            K=e.K,
            cam2world=e.cam2world,
            depth_m=e.depth_m,
            instances=e.instances,
        )
        for k, e in enumerate((eyes["left"], eyes["right"]))
    ]
    return build_row(
        sample_id=sample.sample_id,
        source="synthetic",
        scene_id=sample.scene_id,
        frame_index=0,
        left=views[0],
        right=views[1],
        baseline_m=float(np.linalg.norm(eyes["right"].cam2world[:3, 3] - eyes["left"].cam2world[:3, 3])),
        params=sample.params,
        seed=r.seed,
        recipe_sha256=recipe.sha256,
        encoding=Encoding(r.image_format, r.jpeg_quality, r.png_compression, r.depth_scale),
    )


def write_fragment(parts_dir: Path, plan: ShardPlan, entry: dict[str, Any]) -> Path:
    """Write a shard's manifest fragment ``.parts/NAME.json`` (its manifest entry) atomically."""
    parts_dir.mkdir(exist_ok=True)
    kill_point("fragment-before")
    path = atomic_write(parts_dir / f"{plan.filename}.json", json.dumps(entry, sort_keys=True))
    kill_point("fragment-after")
    return path


class RenderWorker:
    """Renders shards of one recipe with one renderer (the process's shared GL context)."""

    _current: ClassVar[RenderWorker | None] = None

    def __init__(self, spec: WorkerSpec):
        if spec.single_thread_gl:
            # llvmpipe's own threads fight the other worker processes for the cores.
            os.environ.setdefault("LP_NUM_THREADS", "1")
        os.environ["PYOPENGL_PLATFORM"] = spec.backend
        select_backend(spec.backend)
        r = spec.recipe.render
        self.spec = spec
        self.renderer: StageRenderer | None = StageRenderer(
            r.width, r.height, backend=spec.backend, antialias=r.antialias
        )

    @classmethod
    def for_process(cls, spec: WorkerSpec) -> RenderWorker:
        """This process's worker for ``spec``, made on first use and kept between tasks."""
        if cls._current is None or cls._current.spec != spec:
            if cls._current is not None:
                cls._current.close()
            cls._current = cls(spec)
        return cls._current

    def render_shard(self, plan: ShardPlan) -> dict[str, Any]:
        """Render one shard, write it, then write its manifest fragment; returns the entry."""
        if self.renderer is None:
            raise RuntimeError("this RenderWorker was closed")
        recipe, keep = self.spec.recipe, Path(self.spec.usd_dir) if self.spec.usd_dir else None
        # Effects and PNG encoding (OpenCV releases the GIL) of one sample overlap the GL rendering
        # of the next; rows are independent, so the bytes do not depend on this.
        with tempfile.TemporaryDirectory(prefix="surgical3d-") as tmp, ThreadPoolExecutor(1) as encoder:
            futures = [
                encoder.submit(synthetic_row, recipe, *render_sample(recipe, i, self.renderer, Path(tmp), keep))
                for i in plan.indices
            ]
            rows = [f.result() for f in futures]
        path = Path(self.spec.data_dir) / plan.filename
        kill_point("shard-before")
        entry = manifest_entry(plan, write_shard(rows, path))
        kill_point("shard-after")
        write_fragment(path.parent.parent / PARTS_DIR, plan, entry)
        return entry

    def close(self) -> None:
        """Release the renderer handle (the GL context lives until the process exits)."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        if RenderWorker._current is self:
            RenderWorker._current = None


def render_shard_task(spec: WorkerSpec, plan: ShardPlan) -> dict[str, Any]:
    """One task of an executor: render ``plan`` with this process's worker for ``spec``."""
    return RenderWorker.for_process(spec).render_shard(plan)
