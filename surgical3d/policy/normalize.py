"""MEAN_STD normalisation of state and action features from a dataset's ``meta/stats.json``
(LeRobot's ``NormalizerProcessorStep``: (x - mean) / (std + eps), eps = 1e-8), held as buffers
so a saved policy carries the statistics it was trained with."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

EPS = 1e-8


def _buffer_name(key: str) -> str:
    return key.replace(".", "__")


class Normalizer(nn.Module):
    """Per-dimension mean/std of each key in ``stats`` (``{key: {"mean": (D,), "std": (D,)}}``);
    keys missing from ``stats`` at construction cannot be normalised later."""

    def __init__(self, stats: Mapping[str, Mapping[str, object]], keys: tuple[str, ...]):
        super().__init__()
        self.keys = tuple(keys)
        for key in self.keys:
            if key not in stats:
                raise KeyError(f"no stats for {key!r}; the stats hold {sorted(stats)}")
            mean = torch.as_tensor(np.asarray(stats[key]["mean"], np.float32).reshape(-1))
            std = torch.as_tensor(np.asarray(stats[key]["std"], np.float32).reshape(-1))
            if mean.shape != std.shape:
                raise ValueError(f"stats of {key!r}: mean {tuple(mean.shape)} and std {tuple(std.shape)} differ")
            self.register_buffer(f"{_buffer_name(key)}_mean", mean)
            self.register_buffer(f"{_buffer_name(key)}_std", std)

    def _stats(self, key: str) -> tuple[Tensor, Tensor]:
        if key not in self.keys:
            raise KeyError(f"{key!r} is not normalised here; known keys: {list(self.keys)}")
        return getattr(self, f"{_buffer_name(key)}_mean"), getattr(self, f"{_buffer_name(key)}_std")

    def normalize(self, key: str, x: Tensor) -> Tensor:
        """(x - mean) / (std + eps) over the last dimension."""
        mean, std = self._stats(key)
        return (x - mean.to(x.dtype)) / (std.to(x.dtype) + EPS)

    def unnormalize(self, key: str, x: Tensor) -> Tensor:
        """The inverse of :meth:`normalize`."""
        mean, std = self._stats(key)
        return x * (std.to(x.dtype) + EPS) + mean.to(x.dtype)
