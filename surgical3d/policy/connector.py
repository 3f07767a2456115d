"""Connectors by name: the geometry transformer's four token levels of each view → memory tokens
for the query decoder, over one (h, 2w) grid with the left view on the left half and the right
view on the right half, plus the fixed 2-D sine encoding of that grid (POLICY.md §1.1, §5.1).

* ``msfc`` (the paper's): each level through its own Linear to ``level_dim``, the 4 levels
  concatenated along features, a light MLP (Linear, GELU, Linear) to ``d_model``: one memory.
* ``lfc``: only the last level, through the MLP to ``d_model``: one memory.
* ``msc``: each level through its own Linear to ``d_model``: four memories; decoder layer j of L
  cross-attends memory ⌊4j/L⌋ [A: the paper gives no assignment].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from ..model.layers import Mlp
from .config import CONNECTOR_NAMES, PolicyConfig, PolicyConfigError
from .position import sine_position_embedding_2d


def side_by_side(left: Tensor, right: Tensor, grid: tuple[int, int]) -> Tensor:
    """(B, h·w, C) row-major tokens of each view → (B, h·2w, C), row-major over the (h, 2w) grid
    whose columns 0..w-1 are the left view's and w..2w-1 the right view's."""
    h, w = grid
    batch, tokens, channels = left.shape
    if tokens != h * w or right.shape != left.shape:
        raise ValueError(
            f"expected two views of {h}x{w} = {h * w} tokens, got {tuple(left.shape)} and {tuple(right.shape)}"
        )
    grid_lr = torch.cat((left.reshape(batch, h, w, channels), right.reshape(batch, h, w, channels)), dim=2)
    return grid_lr.reshape(batch, h * 2 * w, channels)


class Connector(nn.Module):
    """Base class: ``connector(left_levels, right_levels)`` → a list of ``n_memories`` memories
    (B, h·2w, d_model); ``pos_embed`` (1, h·2w, d_model) is the grid's fixed 2-D sine encoding,
    shared by every memory (the decoder adds it to the cross-attention keys).

    ``level_dims``: widths of the 4 levels (encoder, then 3 decoder layers); ``grid``: (h, w)
    tokens per view.
    """

    name = ""
    n_memories = 1

    def __init__(self, config: PolicyConfig, level_dims: Sequence[int], grid: tuple[int, int]):
        super().__init__()
        if len(level_dims) != 4:
            raise ValueError(f"a connector reads 4 token levels, got widths {list(level_dims)}")
        self.level_dims = tuple(int(d) for d in level_dims)
        self.grid = (int(grid[0]), int(grid[1]))
        self.d_model = config.d_model
        h, w = self.grid
        pe = sine_position_embedding_2d(h, 2 * w, config.d_model)
        # Not in the state dict: a fixed function of the config, recomputed on construction.
        self.register_buffer("pos_embed", pe[None], persistent=False)

    def _check(self, left: Sequence[Tensor], right: Sequence[Tensor]) -> None:
        for side, levels in (("left", left), ("right", right)):
            widths = tuple(t.shape[-1] for t in levels)
            if widths != self.level_dims:
                raise ValueError(f"{side} view: token levels of widths {widths}, expected {self.level_dims}")

    def forward(self, left: Sequence[Tensor], right: Sequence[Tensor]) -> list[Tensor]:
        """``left``/``right``: 4 levels (B, h·w, C_l) each → ``n_memories`` × (B, h·2w, d_model)."""
        self._check(left, right)
        return self.connect(left, right)

    def connect(self, left: Sequence[Tensor], right: Sequence[Tensor]) -> list[Tensor]:
        """The connector's mapping (inputs already checked)."""
        raise NotImplementedError


_REGISTRY: dict[str, type[Connector]] = {}


class _Connectors:
    """The connector registry: ``@connectors.register("name")``, ``connectors.get(name)``."""

    def register(self, name: str) -> Callable[[type[Connector]], type[Connector]]:
        """Class decorator: make a Connector available as ``connector = NAME``."""

        def deco(cls: type[Connector]) -> type[Connector]:
            if name in _REGISTRY and _REGISTRY[name] is not cls:
                raise ValueError(f"connector {name!r} is registered twice")
            cls.name = name
            _REGISTRY[name] = cls
            return cls

        return deco

    def names(self) -> tuple[str, ...]:
        """Registered connector names, sorted."""
        return tuple(sorted(_REGISTRY))

    def get(self, name: str) -> type[Connector]:
        """The Connector class named ``name``; PolicyConfigError listing the known names if none."""
        if name not in _REGISTRY:
            raise PolicyConfigError("connector", name, f"unknown connector; known: {', '.join(self.names())}")
        return _REGISTRY[name]

    def build(self, config: PolicyConfig, level_dims: Sequence[int], grid: tuple[int, int]) -> Connector:
        """The connector ``config.connector`` for levels of ``level_dims`` over a (h, w) grid per view."""
        return self.get(config.connector)(config, level_dims, grid)


connectors = _Connectors()


@connectors.register("msfc")
class MultiScaleFusionConnector(Connector):
    """The paper's MSFC: per-level Linear to ``level_dim``, concatenation, MLP to ``d_model``."""

    def __init__(self, config: PolicyConfig, level_dims: Sequence[int], grid: tuple[int, int]):
        super().__init__(config, level_dims, grid)
        self.proj = nn.ModuleList(nn.Linear(d, config.level_dim) for d in self.level_dims)
        self.mlp = Mlp(4 * config.level_dim, config.connector_hidden, config.d_model)

    def connect(self, left: Sequence[Tensor], right: Sequence[Tensor]) -> list[Tensor]:
        fused = [
            self.mlp(torch.cat([p(t) for p, t in zip(self.proj, view, strict=True)], dim=-1)) for view in (left, right)
        ]
        return [side_by_side(fused[0], fused[1], self.grid)]


@connectors.register("lfc")
class LastLevelConnector(Connector):
    """LFC: only the last level (the final decoder layer), through the MLP to ``d_model``."""

    def __init__(self, config: PolicyConfig, level_dims: Sequence[int], grid: tuple[int, int]):
        super().__init__(config, level_dims, grid)
        self.mlp = Mlp(self.level_dims[-1], config.connector_hidden, config.d_model)

    def connect(self, left: Sequence[Tensor], right: Sequence[Tensor]) -> list[Tensor]:
        return [side_by_side(self.mlp(left[-1]), self.mlp(right[-1]), self.grid)]


@connectors.register("msc")
class MultiScaleConnector(Connector):
    """MSC: each level through its own Linear to ``d_model``, kept as 4 separate memories."""

    n_memories = 4

    def __init__(self, config: PolicyConfig, level_dims: Sequence[int], grid: tuple[int, int]):
        super().__init__(config, level_dims, grid)
        self.proj = nn.ModuleList(nn.Linear(d, config.d_model) for d in self.level_dims)

    def connect(self, left: Sequence[Tensor], right: Sequence[Tensor]) -> list[Tensor]:
        return [side_by_side(p(a), p(b), self.grid) for p, a, b in zip(self.proj, left, right, strict=True)]


if connectors.names() != CONNECTOR_NAMES:  # config.py validates names without importing torch
    raise AssertionError(f"connector registry {connectors.names()} differs from CONNECTOR_NAMES {CONNECTOR_NAMES}")
