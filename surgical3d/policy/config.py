"""``PolicyConfig``: the architecture of the SST policy (POLICY.md §1.1, §5.1) and its presets by
name. No torch at import time, so the command line can build its flags from this dataclass; the
geometry preset is looked up (importing :mod:`surgical3d.model`) only when a config is checked.

Values the paper leaves open are listed, per preset, in ``not_in_paper``: the ``sst-paper`` preset
fills them with the proposal's assumptions (POLICY.md §5.1 [A]), never with the paper's word.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import RecipeError

#: Connector names (the registry in :mod:`.connector` holds exactly these).
CONNECTOR_NAMES = ("lfc", "msc", "msfc")
#: Temporal-ensembling orders (POLICY.md §1.3): ACT's (w_0 = the oldest prediction) or the
#: paper's literal reading (w_0 = offset 0 of the newest chunk).
ENSEMBLE_ORDERS = ("oldest_first", "newest_first")
#: Fields whose value the paper does not give (POLICY.md §1.1 [U]); presets fill them by assumption.
NOT_IN_PAPER = (
    "image_size",
    "level_dim",
    "connector_hidden",
    "n_heads",
    "dim_feedforward",
    "dropout",
    "pre_norm",
    "state_as_token",
    "ensemble_order",
)


class PolicyConfigError(RecipeError):
    """A policy configuration value breaks a rule: names the key, the value and the rule.

    A :class:`RecipeError`, so ``recipe.loading.load_config`` reports it as an OptionError
    naming the option file, like every other strict option value.
    """


@dataclass(frozen=True)
class PolicyConfig:
    """The SST policy: frozen geometry transformer → connector → query decoder → action chunk.

    Defaults are the ``tiny`` preset; ``policy_preset("sst-paper")`` gives the paper's model.
    """

    geometry_preset: str = "tiny"  # geometry transformer preset (model presets: tiny, mast3r-vitl-512, ...)
    image_size: tuple[int, int] = (96, 128)  # (H, W) of each eye's image, multiples of the patch size
    connector: str = "msfc"  # msfc (the paper's) | lfc (last level only) | msc (one memory per level)
    level_dim: int = 32  # msfc: width each of the 4 token levels is projected to before concatenation
    connector_hidden: int = 64  # hidden width of the msfc/lfc MLP (Linear, GELU, Linear)
    d_model: int = 64  # width of the memory tokens, the queries and the decoder; a multiple of 4
    n_layers: int = 2  # query-decoder layers (self-attention, cross-attention, FFN)
    n_heads: int = 4  # attention heads of the decoder; must divide d_model
    dim_feedforward: int = 128  # hidden width of each decoder layer's FFN (ReLU)
    dropout: float = 0.0  # dropout in the decoder layers, in [0, 1)
    pre_norm: bool = False  # LayerNorm before each sub-layer (True) or after the residual (ACT's post-norm)
    chunk_size: int = 20  # k: actions predicted per chunk (one learnable query each)
    state_as_token: bool = True  # the normalised robot state enters as one extra memory token
    ensemble_coeff: float = 0.1  # m of the temporal ensembling weights w_i = exp(-m i)
    ensemble_order: str = "oldest_first"  # oldest_first (ACT: w_0 = the oldest prediction) | newest_first
    freeze_geometry: bool = True  # geometry transformer in eval mode without gradients (the paper's)
    not_in_paper: tuple[str, ...] = NOT_IN_PAPER  # fields whose value the paper leaves open

    def __post_init__(self) -> None:
        for name in ("image_size", "not_in_paper"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        _validate(self)

    @property
    def patch_size(self) -> int:
        """The geometry preset's patch size (pixels per token side)."""
        from ..model.config import preset_config

        return preset_config(self.geometry_preset).patch_size

    @property
    def token_grid(self) -> tuple[int, int]:
        """(h, w) tokens of one view; the memory grid is (h, 2w) with the two views side by side."""
        patch = self.patch_size
        return self.image_size[0] // patch, self.image_size[1] // patch

    def replace(self, **overrides: Any) -> PolicyConfig:
        """A copy with some fields changed (checked again); unknown names raise PolicyConfigError."""
        names = {f.name for f in dataclasses.fields(self)}
        for key in overrides:
            if key not in names:
                raise PolicyConfigError(key, overrides[key], f"unknown policy field (known: {sorted(names)})")
        return dataclasses.replace(self, **overrides)


_POSITIVE = ("level_dim", "connector_hidden", "d_model", "n_layers", "n_heads", "dim_feedforward", "chunk_size")


def _validate(cfg: PolicyConfig) -> None:
    from ..model.config import ModelConfigError, preset_config, preset_names

    try:
        patch = preset_config(cfg.geometry_preset).patch_size
    except ModelConfigError:
        known = ", ".join(preset_names())
        raise PolicyConfigError(
            "geometry_preset", cfg.geometry_preset, f"unknown geometry preset; known: {known}"
        ) from None
    size = cfg.image_size
    if not (isinstance(size, tuple) and len(size) == 2 and all(type(v) is int for v in size)):
        raise PolicyConfigError("image_size", size, "expected (height, width) as two integers")
    if any(v <= 0 or v % patch for v in size):
        raise PolicyConfigError(
            "image_size", size, f"height and width must be positive multiples of the patch size {patch}"
        )
    if cfg.connector not in CONNECTOR_NAMES:
        raise PolicyConfigError("connector", cfg.connector, f"unknown connector; known: {', '.join(CONNECTOR_NAMES)}")
    for name in _POSITIVE:
        value = getattr(cfg, name)
        if type(value) is not int or value < 1:
            raise PolicyConfigError(name, value, "must be an integer >= 1")
    if cfg.d_model % 4:
        raise PolicyConfigError(
            "d_model", cfg.d_model, "must be a multiple of 4 (the 2-D sine encoding pairs sin/cos for y and x)"
        )
    if cfg.d_model % cfg.n_heads:
        raise PolicyConfigError("n_heads", cfg.n_heads, f"must divide d_model = {cfg.d_model}")
    if not (math.isfinite(cfg.dropout) and 0 <= cfg.dropout < 1):
        raise PolicyConfigError("dropout", cfg.dropout, "must be in [0, 1)")
    if not math.isfinite(cfg.ensemble_coeff):
        raise PolicyConfigError("ensemble_coeff", cfg.ensemble_coeff, "must be a finite number")
    if cfg.ensemble_order not in ENSEMBLE_ORDERS:
        raise PolicyConfigError(
            "ensemble_order", cfg.ensemble_order, f"unknown order; known: {', '.join(ENSEMBLE_ORDERS)}"
        )
    fields = {f.name for f in dataclasses.fields(cfg)}
    unknown = [name for name in cfg.not_in_paper if name not in fields]
    if unknown:
        raise PolicyConfigError("not_in_paper", cfg.not_in_paper, f"names no policy field: {', '.join(unknown)}")


# --------------------------------------------------------------------------------------------
# Presets (STYLE rule 4: variants by name through a small registry)

_PRESETS: dict[str, Callable[[], PolicyConfig]] = {}


def register_policy_preset(name: str) -> Callable[[Callable[[], PolicyConfig]], Callable[[], PolicyConfig]]:
    """Decorator registering a zero-argument function that returns a preset's config."""

    def decorator(fn: Callable[[], PolicyConfig]) -> Callable[[], PolicyConfig]:
        if name in _PRESETS:
            raise ValueError(f"policy preset {name!r} is already registered")
        _PRESETS[name] = fn
        return fn

    return decorator


def policy_preset_names() -> tuple[str, ...]:
    """Names of the registered policy presets, sorted."""
    return tuple(sorted(_PRESETS))


def policy_preset(name: str, **overrides: Any) -> PolicyConfig:
    """The config of policy preset ``name`` with ``overrides``; unknown names list the known ones."""
    if name not in _PRESETS:
        known = ", ".join(policy_preset_names())
        raise PolicyConfigError("policy.preset", name, f"unknown policy preset; known: {known}")
    return _PRESETS[name]().replace(**overrides)


@register_policy_preset("tiny")
def _tiny() -> PolicyConfig:
    # CPU tests: the tiny geometry model at 128x96 per eye (8x6 tokens per view, 96 in the
    # side-by-side grid); MSFC 4 x 32 -> 128 -> MLP -> 64; no dropout so overfit checks are quick.
    return PolicyConfig()


@register_policy_preset("sst-paper")
def _sst_paper() -> PolicyConfig:
    # [P] MASt3R ViT-L/16, 12-layer 768-d decoder, k = 100, m = 0.1, frozen geometry.
    # [A] (POLICY.md §5.1) 512x288 per eye (32x18 tokens), MSFC 4 x 256 -> 1024 -> MLP(1024 -> 768
    # -> 768, GELU), 12 heads, FFN 3072, dropout 0.1, post-norm, the state as one memory token.
    return PolicyConfig(
        geometry_preset="mast3r-vitl-512",
        image_size=(288, 512),
        connector="msfc",
        level_dim=256,
        connector_hidden=768,
        d_model=768,
        n_layers=12,
        n_heads=12,
        dim_feedforward=3072,
        dropout=0.1,
        chunk_size=100,
    )
