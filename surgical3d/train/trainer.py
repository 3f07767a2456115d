"""``finetune``: train a geometry model on surgical3d shards — the MASt3R-style geometry
transformer with ConfLoss(Regr3D), or VGGT with its depth, point and camera losses (the model
family's side, chosen by the preset, is a :class:`.family.ModelFamily`; the loop is this one).

AdamW with the published settings (betas 0.9 / 0.95, weight decay 0.05 except norms and
biases), linear warm-up then cosine decay per step, gradient accumulation, bf16 autocast on
CUDA (the DPT heads always run in fp32), optional encoder (or VGGT aggregator) freezing, a
checkpoint every N steps in the family's official layout plus the optimizer state (resume
continues the same trajectory),
held-out evaluation on the val (else test) shards of the --data that have them (AbsRel and
δ<1.25 after per-image median scaling, metric point-map error; none, with a warning, when no
--data has any: pseudo-labels alone),
metrics to CSV (and TensorBoard when installed) and a progress bar.

A rerun into the same RUN resumes, after checking that RUN/config.json holds the same options
(``reset`` starts over instead); metrics.csv rows of steps past the checkpoint of a killed run
are dropped, so an interrupted run ends with the same files as one that was not.
"""

from __future__ import annotations

import json
import logging
import math
import random
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..data import StereoPairs
from ..dataset import LOCK_FILE, DirLock, atomic_write, remove_stale_temporaries
from ..errors import CheckpointError, DatasetError, OptionError
from .augment import augment_pair
from .config import FinetuneConfig, model_family
from .family import GeometryFamily, ModelFamily
from .run_files import MetricsLog, remove_run_files, trim_metrics
from .vggt_family import TRAIN_STATE, VGGTFamily

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint-last.pth"
METRICS = "metrics.csv"
RUN_CONFIG = "config.json"
METRIC_FIELDS = ("step", "lr", "train_loss", "eval_loss", "abs_rel", "delta1", "pts_err_m")
#: Fields that do not change what a run computes: a resume may change them.
RESUME_FREE_FIELDS = ("out", "num_workers", "device", "reset", "threads")
#: Stream tag of the augmentation draws (default_rng([seed, _AUGMENT, step, micro-batch])).
_AUGMENT = 0xA06
_MATCH = 0x3A7C  # the matching loss's draws of correspondences
#: Stream tag of the stereogram draws (default_rng([seed, _STEREOGRAM, step, micro-batch])).
_STEREOGRAM = 0x57E
#: The part of RUN that a run writes and ``reset`` deletes (tb/: TensorBoard event files; the
#: training state beside a VGGT checkpoint).
RUN_FILES = (CHECKPOINT, METRICS, RUN_CONFIG, "tb", TRAIN_STATE)


def family_for(cfg: FinetuneConfig) -> ModelFamily:
    """The family ``cfg.preset`` names: VGGT for ``vggt-*``, else the geometry transformer."""
    return VGGTFamily(cfg) if model_family(cfg.preset) == "vggt" else GeometryFamily(cfg)


def lr_at(step: int, cfg: FinetuneConfig) -> float:
    """Learning rate of optimizer step ``step`` (0-based): linear warm-up, then cosine to min_lr."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.min_lr + (cfg.lr - cfg.min_lr) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: no weight decay for biases and norm weights (every 1-D parameter)."""
    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


class _Batches:
    """Seeded, resumable batches: epoch e uses permutation default_rng([seed, e]) of the items of
    the dataset's epoch e (``set_epoch(e)`` draws the mix of weighted datasets and seeds the
    augmentations); the position (epoch, offset) is part of the checkpoint, so a resumed run
    reads the same batches. An epoch's short last batch is dropped (unless it is the only one)."""

    def __init__(self, dataset, batch_size: int, seed: int, num_workers: int):
        self.dataset, self.batch_size, self.seed, self.num_workers = dataset, batch_size, seed, num_workers
        self.epoch, self.offset = 0, 0

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "offset": self.offset}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.offset = int(state["epoch"]), int(state["offset"])

    def epoch_batches(self, epoch: int) -> list[list[int]]:
        """The item indices of every batch of ``epoch``, in order."""
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.dataset))
        batches = [order[i : i + self.batch_size].tolist() for i in range(0, len(order), self.batch_size)]
        return [b for b in batches if len(b) == self.batch_size] or batches

    def __iter__(self) -> Iterator[Any]:
        from torch.utils.data import DataLoader

        if len(self.dataset) == 0:
            raise DatasetError("<train>", "the training split is empty")
        while True:
            self.dataset.set_epoch(self.epoch)
            # Skip what the checkpoint's offset says was read; the drop of the short last batch
            # is decided on the whole epoch, so a resume at its end does not read it.
            done, pending = 0, []
            for b in self.epoch_batches(self.epoch):
                if done >= self.offset:
                    pending.append(b)
                done += len(b)
            if pending:
                loader = DataLoader(self.dataset, batch_sampler=pending, num_workers=self.num_workers)
                for b, batch in zip(pending, loader, strict=True):
                    self.offset += len(b)
                    yield batch
            self.epoch, self.offset = self.epoch + 1, 0


def _to_device(view: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in view.items()}


def _held_out_specs(cfg: FinetuneConfig) -> list[tuple[str, str]]:
    """(dataset, split) of each --data that has a held-out split: its val shards, else its test
    shards. A dataset with neither (pseudo-labels are all train) is trained on, not evaluated."""
    from ..data import resolve_source

    held = []
    for spec in cfg.data:
        for split in ("val", "test"):
            try:
                if resolve_source(spec, split)[1]:
                    held.append((spec, split))
                    break
            except DatasetError:
                continue
    return held


def _make_datasets(cfg: FinetuneConfig):
    specs: Sequence[str] | list[Sequence[str]] = cfg.data if len(cfg.data) > 1 else cfg.data[0]
    size = cfg.training_size()
    train = StereoPairs(
        specs,
        split="train",
        resolution=size,
        weights=cfg.weights,
        seed=cfg.seed,
        crop=cfg.crop,
        crop_zoom=(float(cfg.crop_zoom[0]), float(cfg.crop_zoom[1])),
        swap_prob=cfg.swap_prob,
        hflip_prob=cfg.hflip_prob,
    )
    held = _held_out_specs(cfg)
    size = cfg.eval_size()  # held-out: whole frames at this size
    splits = {split for _, split in held}
    if not held:  # e.g. pseudo-labels only (all train): train, evaluate nothing, say so
        log.warning("no val or test shards in any --data: the run has no held-out evaluation")
        return train, None
    if len(splits) == 1:
        return train, StereoPairs([d for d, _ in held], split=splits.pop(), resolution=size, seed=cfg.seed)
    # Some datasets hold val, others only test: one held-out set per split, read in turn.
    from torch.utils.data import ConcatDataset

    parts = [
        StereoPairs([d for d, sp in held if sp == split], split=split, resolution=size, seed=cfg.seed)
        for split in ("val", "test")
    ]
    return train, ConcatDataset(parts)


@torch.no_grad()
def evaluate(
    model,
    dataset,
    family: ModelFamily,
    device: torch.device,
    batch_size: int,
    max_batches: int,
    autocast: dict[str, Any],
) -> dict[str, float]:
    """Held-out loss, AbsRel and δ<1.25 of view-1 depth (median scaled), and the metric point-map
    error (mean L2 distance over valid pixels of both views, metres)."""
    from torch.utils.data import DataLoader

    model.eval()
    loss = abs_rel = delta = err = 0.0
    n_batches = n_img = n_px = 0
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    for i, (v1, v2) in enumerate(loader):
        if i >= max_batches:
            break
        sums = family.eval_batch(model, _to_device(v1, device), _to_device(v2, device), autocast)
        loss, n_batches = loss + sums.loss, n_batches + 1
        abs_rel, delta, n_img = abs_rel + sums.abs_rel, delta + sums.delta1, n_img + sums.images
        err, n_px = err + sums.pts_err_m, n_px + sums.pixels
    model.train()
    return {
        "eval_loss": loss / max(n_batches, 1),
        "abs_rel": abs_rel / max(n_img, 1),
        "delta1": delta / max(n_img, 1),
        "pts_err_m": err / max(n_px, 1),
    }


def _save(path: Path, family: ModelFamily, model, optimizer, step: int, batches: _Batches, cfg: FinetuneConfig) -> None:
    extra = {
        "optimizer": optimizer.state_dict(),
        "step": step,
        "data": batches.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "surgical3d": {"finetune": json.dumps(cfg.stored())},
    }
    family.save(path, model, extra)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _apply_resume(state: dict[str, Any], path: Path, family: ModelFamily, model, optimizer, batches: _Batches) -> int:
    try:
        family.load_model_state(model, state["model"])
        optimizer.load_state_dict(state["optimizer"])
        batches.load_state_dict(state["data"])
        torch.set_rng_state(state["torch_rng"])
        return int(state["step"])
    except Exception as err:  # shapes of another architecture, a foreign optimizer state
        raise CheckpointError(path, f"cannot resume from it ({_first_line(err)}); use --reset to start again") from err


def _read_config(path: Path) -> dict[str, Any]:
    """RUN/config.json as a dict; DatasetError naming it when it is not a JSON object."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        reason = _first_line(err)
    else:
        if isinstance(saved, dict):
            return saved
        reason = "not a JSON object"
    raise DatasetError(
        path, f"not a readable run configuration ({reason}); use --reset to start again or another --out"
    )


def check_resume(cfg: FinetuneConfig, saved: dict[str, Any], path: Path) -> None:
    """DatasetError naming ``path`` and every field that differs between the run it holds and
    ``cfg`` (other than RESUME_FREE_FIELDS, and fields either side lacks)."""
    new = cfg.stored()
    diffs = [
        f"{k} {json.dumps(saved[k])} -> {json.dumps(v)}"
        for k, v in new.items()
        if k in saved and k not in RESUME_FREE_FIELDS and saved[k] != v
    ]
    if diffs:
        raise DatasetError(
            path, f"holds a run with other options ({', '.join(diffs)}); use --reset to start again or another --out"
        )


def _device(cfg: FinetuneConfig) -> torch.device:
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise OptionError("--device", cfg.device, "CUDA is not available on this machine")
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device)


def finetune(cfg: FinetuneConfig, *, show_progress: bool = True, stop_at: int | None = None) -> dict[str, Any]:
    """Train per ``cfg``; resumes from RUN/checkpoint-last.pth when it exists (DatasetError if
    RUN holds a run of other options, unless ``cfg.reset``, which starts over). Returns the
    evaluation before and after, and the per-step training losses and pairs
    (``dataset/sample_id`` of view 1) of this process. ``stop_at`` ends this process after that
    step with a checkpoint, as an interruption would (the schedule still runs to ``cfg.steps``).

    Every check (options, data, ``init``, the resume state and configuration) runs before RUN is
    touched, so a refused run changes nothing there. A run killed at any point resumes to the
    same checkpoint and metrics.csv as one that was not.
    """
    cfg.validate()
    cfg = cfg.resolved()
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise OptionError("--out", cfg.out, "exists and is not a directory")
    device = _device(cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    use_bf16 = cfg.amp == "bf16" or (cfg.amp == "auto" and device.type == "cuda")
    autocast: dict[str, Any] = {"device_type": device.type, "dtype": torch.bfloat16, "enabled": use_bf16}
    train_set, held_set = _make_datasets(cfg)
    family = family_for(cfg)
    model = family.build().to(device)
    model.train()
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
    batches = _Batches(train_set, cfg.batch_size, cfg.seed, cfg.num_workers)
    ckpt = out / CHECKPOINT
    state = None
    if not cfg.reset:
        config = out / RUN_CONFIG
        if config.exists():
            check_resume(cfg, _read_config(config), config)
        if ckpt.exists():
            state = family.read_resume(ckpt)
            stored = state.get("surgical3d", {}).get("finetune")
            if not config.exists() and isinstance(stored, str):  # a run of before config.json
                check_resume(cfg, json.loads(stored), ckpt)
    out.mkdir(parents=True, exist_ok=True)
    with DirLock(out / LOCK_FILE, timeout_s=0) as lock:
        if cfg.reset:
            remove_run_files(out, RUN_FILES)
        # Half-written files of a killed run: checkpoint temporaries, atomic_write's.
        for name in (CHECKPOINT, *family.run_files):
            for tmp in out.glob(f"{name}.*.tmp"):
                tmp.unlink(missing_ok=True)
        remove_stale_temporaries(out)
        step = 0 if state is None else _apply_resume(state, ckpt, family, model, optimizer, batches)
        del state
        if step:
            log.info("resuming %s at step %d", out, step)
        atomic_write(out / RUN_CONFIG, json.dumps(cfg.stored(), indent=2))
        trim_metrics(out / METRICS, METRIC_FIELDS, step)
        metrics = MetricsLog(out / METRICS, METRIC_FIELDS)
        try:
            result = _train(
                cfg,
                family,
                model,
                optimizer,
                batches,
                held_set,
                device,
                autocast,
                metrics,
                lock,
                step,
                show_progress,
                stop_at,
            )
        finally:
            metrics.close()
    result["checkpoint"] = str(ckpt)
    return result


def _micro_batches(it: Iterator[Any], cfg: FinetuneConfig, family: ModelFamily, device: torch.device):
    """The ``accum_steps`` batches of one optimizer step, on ``device``, each with the weights of
    its loss terms: its share of the step's pixels of that term, so that the accumulated gradient
    is that of one batch of ``batch_size * accum_steps`` pairs (exactly 1.0 without accumulation)."""
    micro = []
    for _ in range(cfg.accum_steps):
        v1, v2 = next(it)
        micro.append((_to_device(v1, device), _to_device(v2, device)))
    if cfg.accum_steps == 1:
        v1, v2 = micro[0]
        return [(v1, v2, None)]
    counts = [family.term_counts(v1, v2) for v1, v2 in micro]
    totals = [sum(c) for c in zip(*counts, strict=True)]
    weights = [[n / t if t else 0.0 for n, t in zip(c, totals, strict=True)] for c in counts]
    return [(v1, v2, w) for (v1, v2), w in zip(micro, weights, strict=True)]


def _stereograms(v1: dict[str, Any], v2: dict[str, Any], cfg: FinetuneConfig, step: int, micro: int) -> None:
    """Repaint the batch's pairs as stereograms (:mod:`.stereogram`): all of them during the
    first ``stereogram_steps`` steps, then each with probability ``stereogram_prob``; seeded by
    (seed, step, micro-batch), so a resume repaints the same pairs."""
    from .stereogram import stereogram_images

    rng = np.random.default_rng([cfg.seed, _STEREOGRAM, step, micro])
    batch = v1["img"].shape[0]
    pick = np.ones(batch, bool) if step < cfg.stereogram_steps else rng.random(batch) < cfg.stereogram_prob
    if not pick.any():
        return
    img1, img2 = stereogram_images(v1, v2, rng)
    keep = torch.from_numpy(~pick).to(img1.device)[:, None, None, None]
    v1["img"] = torch.where(keep, v1["img"], img1)
    v2["img"] = torch.where(keep, v2["img"], img2)


def _train(
    cfg: FinetuneConfig,
    family: ModelFamily,
    model,
    optimizer,
    batches: _Batches,
    held_set,
    device: torch.device,
    autocast: dict[str, Any],
    metrics: MetricsLog,
    lock: DirLock,
    step: int,
    show_progress: bool,
    stop_at: int | None,
) -> dict[str, Any]:
    from tqdm import tqdm

    out = Path(cfg.out)
    ckpt = out / CHECKPOINT
    tb = _tensorboard(out)
    augment = cfg.augment_options()
    history: list[float] = []
    seen: list[list[str]] = []
    result: dict[str, Any] = {}
    if step == 0 and held_set is not None:
        result["before"] = evaluate(model, held_set, family, device, cfg.batch_size, cfg.eval_batches, autocast)
        metrics.append({"step": 0, **result["before"]})
    it = iter(batches)
    bar = tqdm(total=cfg.steps, initial=step, desc="finetune", unit="step", disable=not show_progress)
    last = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    while step < last:
        lock.refresh()
        lr = lr_at(step, cfg)
        for g in optimizer.param_groups:
            g["lr"] = lr
        optimizer.zero_grad(set_to_none=True)
        total = 0.0
        pairs: list[str] = []
        for micro, (v1, v2, weights) in enumerate(_micro_batches(it, cfg, family, device)):
            if step < cfg.stereogram_steps or cfg.stereogram_prob > 0:
                _stereograms(v1, v2, cfg, step, micro)
            if augment.enabled:  # seeded by (seed, step, micro-batch): a resume draws the same
                rng = np.random.default_rng([cfg.seed, _AUGMENT, step, micro])
                v1["img"], v2["img"] = augment_pair(v1["img"], v2["img"], augment, rng)
            seed = int(np.random.SeedSequence([cfg.seed, _MATCH, step, micro]).generate_state(1)[0])
            terms = family.loss_terms(model, v1, v2, autocast, seed)
            loss = sum(terms) if weights is None else sum(t * w for t, w in zip(terms, weights, strict=True))
            assert isinstance(loss, torch.Tensor)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss is {float(loss)} at step {step}")
            loss.backward()
            total += float(loss.detach())
            pairs += [f"{d}/{i.rsplit('/', 1)[0]}" for d, i in zip(v1["dataset"], v1["instance"], strict=True)]
        optimizer.step()
        step += 1
        history.append(total)
        seen.append(pairs)
        row: dict[str, Any] = {"step": step, "lr": lr, "train_loss": total}
        if held_set is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
            row.update(evaluate(model, held_set, family, device, cfg.batch_size, cfg.eval_batches, autocast))
            result["after"] = {k: row[k] for k in ("eval_loss", "abs_rel", "delta1", "pts_err_m")}
        metrics.append(row)
        if tb is not None:
            for k, v in row.items():
                if k != "step":
                    tb.add_scalar(k, v, step)
        if step % cfg.checkpoint_every == 0 or step == last:
            _save(ckpt, family, model, optimizer, step, batches, cfg)
        bar.set_postfix(loss=f"{total:.4f}", lr=f"{lr:.2e}")
        bar.update(1)
    bar.close()
    if tb is not None:
        tb.close()
    result["train_losses"] = history
    result["train_pairs"] = seen
    return result


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"))
