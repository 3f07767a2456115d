"""The options of ``train-policy`` (torch-free, so the command line starts without torch)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from ..errors import OptionError
from .config import CONNECTOR_NAMES, policy_preset_names

POLICY_KINDS = ("sst", "act")
ACT_PRESETS = ("lerobot", "tiny")
DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class PolicyTrainConfig:
    """Every option of a policy training run (stored in RUN/train_options.json). Steps count
    optimizer updates."""

    data: str  # LeRobot v3.0 demonstration dataset directory (written by surgical3d demos)
    out: str  # run directory: config.json, model.safetensors, train_state.pt, metrics.csv
    policy: str = "sst"  # sst (the paper's policy) | act (the ACT-ResNet18 baseline)
    preset: str = "tiny"  # sst: tiny | sst-paper; act: tiny | lerobot
    connector: str = ""  # sst only: msfc | lfc | msc, instead of the preset's ("" = the preset's)
    geometry_init: str = ""  # sst only: geometry checkpoint model.load_checkpoint reads ("" = random init)
    chunk_size: int = 0  # k, actions predicted per chunk (0 = the preset's)
    steps: int = 1000  # optimizer steps (used when epochs is 0)
    epochs: int = 0  # passes over the frames, each of frames // batch_size steps (0 = use steps)
    batch_size: int = 8  # frames per optimizer step
    lr: float = 1e-4  # peak learning rate (act: the backbone's keeps the preset's ratio to it)
    weight_decay: float = 1e-4  # AdamW weight decay (sst: not on biases and norms)
    warmup_steps: int = 10  # linear warm-up steps, then cosine decay to 0
    grad_clip_norm: float = 10.0  # clip the gradient norm to this (0 = no clipping)
    seed: int = 0  # initialisation, frame order, dropout and the ACT latent
    cache_tokens: bool = True  # sst: compute the frozen geometry tokens of every frame once (small runs)
    device: str = "auto"  # auto (cuda when available) | cpu | cuda
    num_threads: int = 0  # torch CPU threads (0 = torch's default)
    log_every: int = 10  # steps between metrics.csv rows (and the last step)
    save_every: int = 500  # steps between checkpoints (and the last step)
    reset: bool = False  # start RUN over (delete its weights, state and metrics) instead of resuming

    def validate(self) -> None:
        """Raise :class:`OptionError` (``--flag = value: rule``) at the first broken rule."""
        for name in ("data", "out"):
            if not getattr(self, name):
                raise OptionError(f"--{name}", getattr(self, name), "a directory is needed")
        if self.policy not in POLICY_KINDS:
            raise OptionError("--policy", self.policy, f"unknown policy (known: {', '.join(POLICY_KINDS)})")
        presets = policy_preset_names() if self.policy == "sst" else ACT_PRESETS
        if self.preset not in presets:
            raise OptionError("--preset", self.preset, f"unknown {self.policy} preset (known: {', '.join(presets)})")
        if self.policy != "sst":
            for name in ("connector", "geometry_init"):
                if getattr(self, name):
                    raise OptionError(f"--{name.replace('_', '-')}", getattr(self, name), "only for --policy sst")
        if self.connector and self.connector not in CONNECTOR_NAMES:
            raise OptionError("--connector", self.connector, f"unknown connector (known: {', '.join(CONNECTOR_NAMES)})")
        for name in ("steps", "batch_size", "log_every", "save_every"):
            if getattr(self, name) < 1:
                raise OptionError(f"--{name.replace('_', '-')}", getattr(self, name), "must be >= 1")
        for name in ("chunk_size", "epochs", "warmup_steps", "num_threads", "seed"):
            if getattr(self, name) < 0:
                raise OptionError(f"--{name.replace('_', '-')}", getattr(self, name), "must be >= 0")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise OptionError("--lr", self.lr, "must be a finite number > 0")
        for name in ("weight_decay", "grad_clip_norm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise OptionError(f"--{name.replace('_', '-')}", value, "must be a finite number >= 0")
        if self.device not in DEVICES:
            raise OptionError("--device", self.device, f"must be one of {', '.join(DEVICES)}")

    def stored(self) -> dict[str, Any]:
        """The options as RUN/train_options.json holds them (``reset`` left out)."""
        return {k: v for k, v in asdict(self).items() if k != "reset"}
