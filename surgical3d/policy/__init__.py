"""Visuomotor policies over the geometry transformer's multi-level tokens (SST) and the ACT
baseline, trained on :mod:`surgical3d.demos` datasets (issue 17).

Names are imported on first use (torch is heavy): ``PolicyConfig``, ``policy_preset``,
``SSTPolicy``, ``ACTConfig``, ``ACTPolicy``, ``act_preset``, ``TemporalEnsembler``,
``ActionQueue``, ``save_policy``, ``load_policy``, ``build_policy``, ``DemoFrames``,
``TokenCache``, ``PolicyTrainConfig``, ``train_policy``, ``eval_policy``.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_NAMES = {
    "PolicyConfig": ".config",
    "PolicyConfigError": ".config",
    "policy_preset": ".config",
    "policy_preset_names": ".config",
    "register_policy_preset": ".config",
    "connectors": ".connector",
    "QueryDecoder": ".decoder",
    "SSTPolicy": ".sst",
    "ACTConfig": ".act",
    "ACTPolicy": ".act",
    "act_preset": ".act",
    "TemporalEnsembler": ".ensemble",
    "ActionQueue": ".ensemble",
    "Normalizer": ".normalize",
    "LoadedPolicy": ".checkpoint",
    "build_policy": ".checkpoint",
    "save_policy": ".checkpoint",
    "load_policy": ".checkpoint",
    "DemoFrames": ".data",
    "TokenCache": ".data",
    "PolicyTrainConfig": ".train_config",
    "train_policy": ".train",
    "eval_policy": ".evaluate",
    "summary_text": ".evaluate",
}

__all__ = sorted(_NAMES)


def __getattr__(name: str) -> Any:
    if name in _NAMES:
        return getattr(import_module(_NAMES[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
