"""``train-policy``: behaviour cloning of the SST policy or the ACT baseline on a LeRobot v3.0
demonstration dataset (POLICY.md §5.3).

AdamW (SST: no weight decay on biases and norms; ACT: its ``get_optim_params`` groups, the
backbone's learning rate in the preset's ratio to ``lr``), linear warm-up then cosine decay to 0
per step, gradient-norm clipping, bf16 autocast on CUDA only, uniform sampling over frames
(epoch e reads permutation ``default_rng([seed, e])`` in batches; a short last batch is dropped).
With ``cache_tokens`` the frozen geometry transformer's tokens of every frame are computed once
(:class:`.data.TokenCache`, kept in RUN/tokens.pt so a resume does not recompute them).

RUN holds the policy as :func:`.checkpoint.save_policy` writes it (config.json,
model.safetensors), ``train_options.json`` (the options of the run), ``train_state.pt`` (the
optimizer, the scheduler, the step, the torch/numpy RNG states, the sampler position and the
trained weights) and ``metrics.csv``. Both checkpoints are written every ``save_every`` steps and
at the end, train_state.pt last: it is the commit point, so a run killed anywhere resumes from a
consistent state. A rerun with the same options continues and ends with the same weights and
metrics.csv rows as an uninterrupted run; rows of steps past the checkpoint of a killed run are
dropped and redone. RUN is locked (``DirLock``) while a run writes it.
"""

from __future__ import annotations

import io
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..dataset.layout import LOCK_FILE, DirLock, atomic_write, remove_stale_temporaries
from ..errors import CheckpointError, DatasetError, OptionError
from ..train.run_files import MetricsLog, remove_run_files, trim_metrics
from .checkpoint import CONFIG_FILE, WEIGHTS_FILE, build_policy, save_policy
from .config import PolicyConfigError, policy_preset
from .data import ACTION, STATE, DemoFrames, TokenCache, estimated_cache_bytes, fingerprint, gib
from .train_config import PolicyTrainConfig

log = logging.getLogger(__name__)

TRAIN_STATE = "train_state.pt"
METRICS = "metrics.csv"
RUN_OPTIONS = "train_options.json"
TOKENS = "tokens.pt"
#: What a run writes in RUN, and ``reset`` deletes.
RUN_FILES = (TRAIN_STATE, METRICS, RUN_OPTIONS, TOKENS, CONFIG_FILE, WEIGHTS_FILE)
#: Options that do not change what a run computes: a resume may change them.
RESUME_FREE_FIELDS = ("out", "device", "num_threads", "log_every", "save_every", "reset")
#: metrics.csv columns: these, then the policy's own metrics.
BASE_FIELDS = ("step", "loss", "lr", "seconds")
POLICY_METRICS = {"sst": ("mse", "l1"), "act": ("l1", "kld")}
#: Refuse a token cache larger than this (the paper preset needs ≈ 7.7 MB a frame).
MAX_CACHE_BYTES = 16 * 2**30


# --------------------------------------------------------------------------------------------
# Building blocks


def lr_factor(step: int, warmup_steps: int, total_steps: int) -> float:
    """The learning-rate multiplier of optimizer step ``step`` (0-based): (step + 1) / warmup
    during the warm-up, then a cosine from 1 to 0 at ``total_steps``."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    t = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


class FrameSampler:
    """Seeded, resumable batches of frame indices: epoch e is permutation
    ``default_rng([seed, e])`` of the frames cut into batches of ``batch_size``; its short last
    batch is dropped unless it is the only one. The position (epoch, batch) is saved with the run."""

    def __init__(self, num_frames: int, batch_size: int, seed: int):
        self.num_frames, self.batch_size, self.seed = num_frames, batch_size, seed
        self.epoch, self.offset = 0, 0

    @property
    def batches_per_epoch(self) -> int:
        """Batches in one epoch."""
        return max(1, self.num_frames // self.batch_size)

    def epoch_batches(self, epoch: int) -> list[np.ndarray]:
        """The frame indices of every batch of ``epoch``, in order."""
        order = np.random.default_rng([self.seed, epoch]).permutation(self.num_frames)
        n = self.batch_size
        return [order[i * n : (i + 1) * n] for i in range(self.batches_per_epoch)]

    def next(self) -> np.ndarray:
        """The next batch's frame indices."""
        if self.offset >= self.batches_per_epoch:
            self.epoch, self.offset = self.epoch + 1, 0
        batch = self.epoch_batches(self.epoch)[self.offset]
        self.offset += 1
        return batch

    def state_dict(self) -> dict[str, int]:
        """The position, for train_state.pt."""
        return {"epoch": self.epoch, "offset": self.offset}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Continue at a saved position."""
        self.epoch, self.offset = int(state["epoch"]), int(state["offset"])


def total_steps(cfg: PolicyTrainConfig, num_frames: int) -> int:
    """Optimizer steps of the run: ``epochs`` × batches per epoch, or ``steps``."""
    if cfg.epochs:
        return cfg.epochs * FrameSampler(num_frames, cfg.batch_size, cfg.seed).batches_per_epoch
    return cfg.steps


def policy_config(cfg: PolicyTrainConfig) -> Any:
    """The architecture the options describe: the preset with ``connector`` and ``chunk_size``."""
    if cfg.policy == "sst":
        overrides: dict[str, Any] = {}
        if cfg.connector:
            overrides["connector"] = cfg.connector
        if cfg.chunk_size:
            overrides["chunk_size"] = cfg.chunk_size
        try:
            return policy_preset(cfg.preset, **overrides)
        except PolicyConfigError as err:
            raise OptionError(f"--{err.key.replace('_', '-')}", err.value, err.reason) from None
    from .act import act_preset

    base = act_preset(cfg.preset)
    if not cfg.chunk_size:
        return base
    return act_preset(cfg.preset, chunk_size=cfg.chunk_size, n_action_steps=min(base.n_action_steps, cfg.chunk_size))


def _geometry(cfg: PolicyTrainConfig, pcfg: Any):
    """The geometry transformer of ``geometry_init`` (None: the preset's, randomly initialised);
    it must be the preset's architecture, which ``load_policy`` rebuilds."""
    if not cfg.geometry_init:
        return None
    from ..model import GeometryTransformer, load_checkpoint
    from ..model.config import preset_config

    loaded = load_checkpoint(cfg.geometry_init)
    if not isinstance(loaded.model, GeometryTransformer):
        raise CheckpointError(
            cfg.geometry_init,
            f"holds a {type(loaded.model).__name__} model; the SST policy needs a DUSt3R/MASt3R geometry transformer",
        )
    if loaded.model.config != preset_config(pcfg.geometry_preset):
        raise OptionError(
            "--geometry-init",
            cfg.geometry_init,
            f"its architecture is not the geometry preset {pcfg.geometry_preset!r} of --preset {cfg.preset}",
        )
    return loaded.model


def _param_groups(cfg: PolicyTrainConfig, policy: Any) -> list[dict[str, Any]]:
    if cfg.policy == "act":
        scale = cfg.lr / policy.config.optimizer_lr  # the backbone keeps the preset's lr ratio
        return [{**g, "lr": g["lr"] * scale} if "lr" in g else g for g in policy.get_optim_params()]
    from ..train.trainer import param_groups

    return param_groups(policy, cfg.weight_decay)


def _device(cfg: PolicyTrainConfig) -> torch.device:
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise OptionError("--device", cfg.device, "CUDA is not available on this machine")
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device)


def _frozen_prefix(cfg: PolicyTrainConfig, pcfg: Any) -> str | None:
    """State-dict prefix of the weights training never changes (saved in model.safetensors only)."""
    return "geometry." if cfg.policy == "sst" and pcfg.freeze_geometry else None


# --------------------------------------------------------------------------------------------
# Run files


def _read_options(path: Path) -> dict[str, Any]:
    try:
        saved = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        reason = type(err).__name__
    else:
        if isinstance(saved, dict):
            return saved
        reason = "not a JSON object"
    raise DatasetError(
        path, f"not a readable run configuration ({reason}); use --reset to start again or another --out"
    )


def check_resume(cfg: PolicyTrainConfig, saved: dict[str, Any], path: Path) -> None:
    """DatasetError naming ``path`` and every option that differs between the run it holds and
    ``cfg`` (other than RESUME_FREE_FIELDS)."""
    diffs = [
        f"{k} {json.dumps(saved[k])} -> {json.dumps(v)}"
        for k, v in cfg.stored().items()
        if k in saved and k not in RESUME_FREE_FIELDS and saved[k] != v
    ]
    if diffs:
        raise DatasetError(
            path, f"holds a run with other options ({', '.join(diffs)}); use --reset to start again or another --out"
        )


_STATE_KEYS = ("step", "model", "optimizer", "scheduler", "sampler", "torch_rng", "numpy_rng", "seconds")


def _read_state(path: Path) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # arbitrary bytes make the unpickler fail in arbitrary ways
        raise CheckpointError(
            path, f"cannot resume from it: not a readable torch file ({type(err).__name__}); use --reset to start again"
        ) from err
    missing = [k for k in _STATE_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(path, f"holds no training state (no {', '.join(missing)}); use --reset to start again")
    return state


def _numpy_rng() -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # type: ignore[misc]
    return {
        "name": name,
        "keys": torch.from_numpy(np.asarray(keys, np.int64)),
        "pos": pos,
        "gauss": (has_gauss, cached),
    }


def _set_numpy_rng(state: dict[str, Any]) -> None:
    keys = state["keys"].numpy().astype(np.uint32)
    np.random.set_state((state["name"], keys, int(state["pos"]), int(state["gauss"][0]), float(state["gauss"][1])))


def _write_state(path: Path, state: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write(path, buf.getvalue())


# --------------------------------------------------------------------------------------------
# The run


@dataclass
class _Run:
    """Everything one training process holds."""

    cfg: PolicyTrainConfig
    kind: str
    pcfg: Any
    frames: DemoFrames
    stats: dict[str, dict[str, np.ndarray]]
    policy: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    sampler: FrameSampler
    device: torch.device
    total: int
    step: int = 0
    seconds: float = 0.0


def _setup(cfg: PolicyTrainConfig) -> _Run:
    device = _device(cfg)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    pcfg = policy_config(cfg)
    image_size = tuple(pcfg.image_size) if cfg.policy == "sst" else None
    frames = DemoFrames(cfg.data, pcfg.chunk_size, image_size)  # type: ignore[arg-type]
    all_stats = frames.stats()
    stats = {k: all_stats[k] for k in (STATE, ACTION)}
    geometry = _geometry(cfg, pcfg) if cfg.policy == "sst" else None
    try:
        policy = build_policy(cfg.policy, pcfg, frames.action_dim, frames.state_dim, stats, geometry=geometry)
    except ValueError as err:  # a geometry that does not fit the image size, stats of other widths
        raise OptionError("--data", cfg.data, str(err)) from None
    policy.to(device).train()
    optimizer = torch.optim.AdamW(_param_groups(cfg, policy), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total = total_steps(cfg, len(frames))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg.warmup_steps, total))
    sampler = FrameSampler(len(frames), cfg.batch_size, cfg.seed)
    return _Run(cfg, cfg.policy, pcfg, frames, stats, policy, optimizer, scheduler, sampler, device, total)


def _resume(run: _Run, state: dict[str, Any], out: Path) -> None:
    from safetensors.torch import load_file

    path = out / TRAIN_STATE
    try:
        weights = load_file(str(out / WEIGHTS_FILE))
    except Exception as err:  # missing, or safetensors' own SafetensorError
        raise CheckpointError(
            out / WEIGHTS_FILE, f"cannot resume without the saved policy weights ({type(err).__name__})"
        ) from err
    try:
        run.policy.load_state_dict(weights)
        run.policy.load_state_dict(state["model"], strict=False)
        run.optimizer.load_state_dict(state["optimizer"])
        run.scheduler.load_state_dict(state["scheduler"])
        run.sampler.load_state_dict(state["sampler"])
        torch.set_rng_state(state["torch_rng"])
        if run.device.type == "cuda" and state.get("cuda_rng") is not None:
            torch.cuda.set_rng_state(state["cuda_rng"], run.device)
        _set_numpy_rng(state["numpy_rng"])
    except Exception as err:  # shapes of another architecture, a foreign optimizer state
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(path, f"cannot resume from it ({first}); use --reset to start again") from err
    run.step, run.seconds = int(state["step"]), float(state["seconds"])


def _checkpoint(run: _Run, out: Path) -> None:
    """model.safetensors + config.json, then train_state.pt (the commit point)."""
    save_policy(
        out,
        run.policy,
        run.kind,
        run.pcfg,
        run.frames.action_dim,
        run.frames.state_dim,
        run.stats,
        image_size=list(run.frames.image_size),
        chunk_size=int(run.pcfg.chunk_size),
        data=str(run.frames.root),
        trained_steps=run.step,
    )
    frozen = _frozen_prefix(run.cfg, run.pcfg)
    model = {
        k: v.detach().cpu().clone()
        for k, v in run.policy.state_dict().items()
        if frozen is None or not k.startswith(frozen)
    }
    state = {
        "step": run.step,
        "model": model,
        "optimizer": run.optimizer.state_dict(),
        "scheduler": run.scheduler.state_dict(),
        "sampler": run.sampler.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "cuda_rng": torch.cuda.get_rng_state(run.device) if run.device.type == "cuda" else None,
        "numpy_rng": _numpy_rng(),
        "seconds": run.seconds,
    }
    _write_state(out / TRAIN_STATE, state)


def _token_cache(run: _Run, out: Path, autocast: dict[str, Any]) -> TokenCache | None:
    if run.kind != "sst" or not run.cfg.cache_tokens or not run.pcfg.freeze_geometry:
        return None
    need = estimated_cache_bytes(run.policy, len(run.frames))
    if need > MAX_CACHE_BYTES:
        raise OptionError(
            "--cache-tokens",
            True,
            f"the tokens of {len(run.frames)} frames need {gib(need)} (over {gib(MAX_CACHE_BYTES)}); use --no-cache-tokens",
        )
    fp = fingerprint(run.policy, run.frames)
    cache = TokenCache.load(out / TOKENS, fp, run.device)
    if cache is None:
        cache = TokenCache.compute(run.policy, run.frames, autocast=autocast)
        cache.save(out / TOKENS)
    return cache


def train_policy(
    cfg: PolicyTrainConfig, progress: Callable[[int, int], None] | None = None, *, stop_at: int | None = None
) -> dict[str, Any]:
    """Train per ``cfg``; resumes from RUN/train_state.pt when it exists (DatasetError if RUN
    holds a run of other options, unless ``cfg.reset``, which starts over). ``progress(n, total)``
    is called with the steps done (n at a time). ``stop_at`` ends this process after that step
    with a checkpoint, as an interruption would (the schedule still runs to the total).

    Returns the final metrics: ``step``, ``steps`` (the total), ``loss``, ``lr``, ``seconds``,
    the policy's metrics of the last step, ``losses`` (every step of this process),
    ``resumed_from`` and ``run``. Every check (options, data, geometry_init, the resume state)
    runs before RUN is touched, so a refused run changes nothing there.
    """
    cfg.validate()
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise OptionError("--out", cfg.out, "exists and is not a directory")
    run = _setup(cfg)
    state = None
    if not cfg.reset:
        options = out / RUN_OPTIONS
        if options.exists():
            check_resume(cfg, _read_options(options), options)
        if (out / TRAIN_STATE).exists():
            state = _read_state(out / TRAIN_STATE)
    if state is not None:
        _resume(run, state, out)
        del state
    use_bf16 = run.device.type == "cuda"
    autocast: dict[str, Any] = {"device_type": run.device.type, "dtype": torch.bfloat16, "enabled": use_bf16}
    fields = [*BASE_FIELDS, *POLICY_METRICS[run.kind]]
    out.mkdir(parents=True, exist_ok=True)
    with DirLock(out / LOCK_FILE, timeout_s=0) as lock:
        if cfg.reset:
            remove_run_files(out, RUN_FILES)
        remove_stale_temporaries(out)
        if run.step:
            log.info("resuming %s at step %d", out, run.step)
        atomic_write(out / RUN_OPTIONS, json.dumps(cfg.stored(), indent=2))
        trim_metrics(out / METRICS, fields, run.step)
        cache = _token_cache(run, out, autocast)
        metrics = MetricsLog(out / METRICS, fields)
        try:
            result = _train(run, cache, autocast, metrics, lock, out, progress, stop_at)
        finally:
            metrics.close()
    return result


def _train(
    run: _Run,
    cache: TokenCache | None,
    autocast: dict[str, Any],
    metrics: MetricsLog,
    lock: DirLock,
    out: Path,
    progress: Callable[[int, int], None] | None,
    stop_at: int | None,
) -> dict[str, Any]:
    cfg, policy = run.cfg, run.policy
    start = run.step
    last = run.total if stop_at is None else min(stop_at, run.total)
    params = [p for g in run.optimizer.param_groups for p in g["params"]]
    if progress is not None and start:
        progress(start, run.total)
    result: dict[str, Any] = {"resumed_from": start, "steps": run.total, "run": str(out)}
    losses: list[float] = []
    policy.train()
    t0 = time.monotonic() - run.seconds
    while run.step < last:
        lock.refresh()
        idx = run.sampler.next()
        batch = run.frames.batch(idx, images=cache is None)
        batch = {k: v.to(run.device, non_blocking=True) for k, v in batch.items()}
        lr = float(run.optimizer.param_groups[0]["lr"])
        with torch.autocast(**autocast):
            if run.kind == "sst":
                loss, values = policy(batch, tokens=None if cache is None else cache.get(idx))
            else:
                loss, values = policy(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss is {float(loss)} at step {run.step}")
        run.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip_norm)
        run.optimizer.step()
        run.scheduler.step()
        run.step += 1
        run.seconds = time.monotonic() - t0
        losses.append(float(loss.detach()))
        row = {"step": run.step, "loss": losses[-1], "lr": lr, "seconds": round(run.seconds, 3)}
        row.update({k: float(v) for k, v in values.items()})
        if run.step % cfg.log_every == 0 or run.step == last:
            metrics.append(row)
        if run.step % cfg.save_every == 0 or run.step == last:
            _checkpoint(run, out)
        result.update(row)
        if progress is not None:
            progress(1, run.total)
    result["step"] = run.step
    result["losses"] = losses
    return result
