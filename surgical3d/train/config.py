"""``FinetuneConfig``: every option of a finetuning run (stored in RUN/config.json). No torch here,
so the command line can build its flags from this dataclass without importing torch."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from ..errors import OptionError
from .augment import AugmentOptions


@dataclass(frozen=True)
class FinetuneConfig:
    """Everything a run needs; stored in RUN/config.json. Steps count optimizer updates."""

    data: list[str]  # dataset directories (or shard files, globs), mixed by ``weights``
    out: str  # run directory: checkpoints, metrics.csv, config.json
    weights: list[float] | None = None  # mixing weights, one per --data
    preset: str = "tiny"  # tiny | dust3r-vitl-512-dpt | mast3r-vitl-512
    init: str | None = None  # checkpoint to start from (official .pth, ours, or safetensors)
    resolution: tuple[int, int] = (64, 48)  # training crop (W, H), multiples of 16
    steps: int = 100  # optimizer steps
    batch_size: int = 4  # pairs per batch
    accum_steps: int = 1  # gradient accumulation: batches per optimizer step
    lr: float = 1e-4  # peak learning rate
    min_lr: float = 1e-6  # end of the cosine decay
    warmup_steps: int = 10  # linear warm-up steps
    weight_decay: float = 0.05  # AdamW (not on biases and norms)
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW
    alpha: float = 0.2  # ConfLoss
    norm_mode: str = "?avg_dis"  # metric datasets keep their scale (MASt3R); avg_dis: scale-invariant (DUSt3R)
    depth_weight: float = 0.0  # weight of the scale-invariant log-depth term added to ConfLoss (train.depth_term)
    freeze: str = "none"  # none | encoder
    eval_every: int = 50  # steps between held-out evaluations
    eval_batches: int = 8  # held-out batches per evaluation
    checkpoint_every: int = 50  # steps between checkpoints
    num_workers: int = 0  # DataLoader worker processes
    threads: int = 0  # torch CPU threads (0: torch's default; 1 is much faster on a loaded machine)
    seed: int = 0  # data order and initialisation
    device: str = "auto"  # auto | cpu | cuda
    amp: str = "auto"  # auto (bf16 on CUDA, none on CPU) | bf16 (CPU too) | none
    reset: bool = False  # start RUN over (delete its checkpoint and metrics) instead of resuming
    crop: str = "center"  # center | random: where the training crop window lies (K follows it)
    # Sim-to-real augmentation of the training images (surgical3d.train.augment; 0 = off):
    aug_exposure_ev: float = 0.0  # exposure shift in [-ev, +ev] stops, clipped like a sensor
    aug_colour: float = 0.0  # contrast / saturation in [1-s, 1+s], white-balance gains in [1-s/4, 1+s/4]
    aug_blur_px: float = 0.0  # Gaussian blur sigma in [0, blur] pixels
    aug_noise: float = 0.0  # read-noise sigma in [0, noise] (image in [0, 1]), plus shot noise
    aug_jpeg_quality: int = 0  # JPEG round trip at a quality in [q, 95]; 0 = off
    aug_specular: float = 0.0  # mean number of saturated highlights added per view
    extra: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        if not self.data:
            raise OptionError("--data", self.data, "at least one dataset is needed")
        if self.weights is not None and len(self.weights) != len(self.data):
            raise OptionError("--weight", self.weights, f"give one weight per --data ({len(self.data)})")
        if self.weights is not None and not all(w > 0 and math.isfinite(w) for w in self.weights):
            raise OptionError("--weight", self.weights, "every weight must be a finite number > 0")
        w, h = self.resolution
        if w % 16 or h % 16 or w <= 0 or h <= 0:
            raise OptionError("--resolution", f"{w}x{h}", "width and height must be positive multiples of 16")
        for name in ("steps", "batch_size", "accum_steps", "eval_every", "checkpoint_every", "eval_batches"):
            if getattr(self, name) < 1:
                raise OptionError(f"--{name.replace('_', '-')}", getattr(self, name), "must be >= 1")
        if self.freeze not in ("none", "encoder"):
            raise OptionError("--freeze", self.freeze, "must be 'none' or 'encoder'")
        if self.amp not in ("auto", "bf16", "none"):
            raise OptionError("--amp", self.amp, "must be 'auto', 'bf16' or 'none'")
        if self.device not in ("auto", "cpu", "cuda"):
            raise OptionError("--device", self.device, "must be 'auto', 'cpu' or 'cuda'")
        if self.threads < 0:
            raise OptionError("--threads", self.threads, "must be >= 0 (0: torch's default)")
        if self.crop not in ("center", "random"):
            raise OptionError("--crop", self.crop, "must be 'center' or 'random'")
        if self.norm_mode.lstrip("?") not in ("avg_dis", "avg_log1p"):
            raise OptionError("--norm-mode", self.norm_mode, "must be [?]avg_dis or [?]avg_log1p")
        for name in ("alpha", "depth_weight"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise OptionError(f"--{name.replace('_', '-')}", value, "must be a finite number >= 0")
        self.augment_options().validate()

    def augment_options(self) -> AugmentOptions:
        """The ``aug_*`` fields as :class:`surgical3d.train.augment.AugmentOptions`."""
        return AugmentOptions(**{f.name: getattr(self, f"aug_{f.name}") for f in fields(AugmentOptions)})

    def stored(self) -> dict[str, Any]:
        """The configuration as RUN/config.json holds it (JSON values; ``reset`` left out)."""
        return {k: v for k, v in json.loads(json.dumps(asdict(self))).items() if k != "reset"}
