"""Saving and loading a trained policy run: ``config.json`` (the policy kind, its config, the
action/state widths and the dataset stats it normalises with) and ``model.safetensors`` (the
weights, LeRobot's file names). A frozen geometry transformer is saved with the policy, so a
run loads without the checkpoint it was initialised from."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..dataset.layout import atomic_write
from ..errors import CheckpointError
from .train_config import POLICY_KINDS

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


@dataclass
class LoadedPolicy:
    """A policy ready to run: ``policy`` (eval mode), ``kind`` ("sst" | "act"), its ``config``,
    the per-eye ``image_size`` (H, W) and ``chunk_size`` it predicts, and the saved ``meta``."""

    policy: nn.Module
    kind: str
    config: Any
    image_size: tuple[int, int]
    chunk_size: int
    meta: dict[str, Any]


def _jsonable(stats: dict[str, dict[str, Any]]) -> dict[str, dict[str, list]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def build_policy(kind: str, config: Any, action_dim: int, state_dim: int, stats: dict, geometry=None) -> nn.Module:
    """A fresh policy of ``kind`` ("sst" or "act")."""
    if kind == "sst":
        from .sst import SSTPolicy

        return SSTPolicy(config, action_dim, state_dim, stats, geometry=geometry)
    if kind == "act":
        from .act import ACTPolicy

        return ACTPolicy(config, action_dim, state_dim, stats)
    raise ValueError(f"unknown policy kind {kind!r} (known: {list(POLICY_KINDS)})")


def policy_image_size(kind: str, config: Any) -> tuple[int, int]:
    """The (H, W) per eye a policy reads: SST's ``image_size``; ACT reads any size (the
    config's ``image_size`` when it has one, else the dataset's)."""
    size = getattr(config, "image_size", None)
    return (int(size[0]), int(size[1])) if size is not None else (0, 0)


def save_policy(
    run: str | Path, policy: nn.Module, kind: str, config: Any, action_dim: int, state_dim: int, stats: dict, **meta
) -> Path:
    """Write ``run/config.json`` and ``run/model.safetensors`` (each atomically)."""
    from safetensors.torch import save

    run = Path(run)
    run.mkdir(parents=True, exist_ok=True)
    # The geometry's DPT heads name some tensors twice (scratch.layerX_rn / layer_rn.i), and
    # safetensors refuses shared memory: a name whose storage was already taken gets a copy.
    state: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for key, value in policy.state_dict().items():
        tensor = value.detach().cpu().contiguous()
        ptr = tensor.untyped_storage().data_ptr()
        state[key] = tensor.clone() if ptr in seen and tensor.numel() else tensor
        seen.add(ptr)
    atomic_write(run / WEIGHTS_FILE, save(state))
    doc = {
        "type": kind,
        "config": dataclasses.asdict(config),
        "action_dim": int(action_dim),
        "state_dim": int(state_dim),
        "stats": _jsonable(stats),
        **meta,
    }
    return atomic_write(run / CONFIG_FILE, json.dumps(doc, indent=1, sort_keys=True))


def load_policy(run: str | Path, device: str | torch.device = "cpu") -> LoadedPolicy:
    """The policy saved in ``run`` (a folder with config.json and model.safetensors)."""
    from safetensors.torch import load_file

    run = Path(run)
    cfg_path, w_path = run / CONFIG_FILE, run / WEIGHTS_FILE
    try:
        doc = json.loads(cfg_path.read_text())
    except OSError as err:
        raise CheckpointError(cfg_path, f"cannot read the policy config: {err.strerror}") from err
    except ValueError as err:
        raise CheckpointError(cfg_path, f"not JSON: {err}") from err
    kind = doc.get("type")
    if kind not in POLICY_KINDS:
        raise CheckpointError(cfg_path, f"type = {kind!r}: not a policy kind (known: {list(POLICY_KINDS)})")
    if kind == "sst":
        from .config import PolicyConfig

        cls: Any = PolicyConfig
    else:
        from .act import ACTConfig

        cls = ACTConfig
    fields = {f.name for f in dataclasses.fields(cls)}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in doc.get("config", {}).items() if k in fields}
    config = cls(**values)
    stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in doc["stats"].items()}
    policy = build_policy(kind, config, doc["action_dim"], doc["state_dim"], stats)
    try:
        state = load_file(str(w_path))
    except (OSError, Exception) as err:  # safetensors raises its own SafetensorError
        raise CheckpointError(w_path, f"cannot read the policy weights: {err}") from err
    missing, unexpected = policy.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            w_path, f"weights do not fit the config: missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    policy.to(device).eval()
    image_size = tuple(doc.get("image_size") or policy_image_size(kind, config))
    return LoadedPolicy(policy, kind, config, (int(image_size[0]), int(image_size[1])), int(config.chunk_size), doc)
