"""Geometry-transformer configuration: a frozen dataclass, named presets, and the official string.

Official DUSt3R/MASt3R checkpoints describe their architecture by a constructor call kept as a
string in ``args.model`` (docs/GEOMETRY_TRANSFORMER.md §1.2), which the official code ``eval``s. We
parse that string with :mod:`ast` instead, accepting only literal keyword arguments, and we write
the same form back so that official loaders can rebuild our checkpoints.
"""

from __future__ import annotations

import ast
import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from ..errors import RecipeError

INF = math.inf

#: Class names of the two official architectures that appear in ``args.model``.
ARCH_DUST3R = "AsymmetricCroCo3DStereo"
ARCH_MAST3R = "AsymmetricMASt3R"
KNOWN_ARCHS = (ARCH_DUST3R, ARCH_MAST3R)

Mode = tuple[str, float, float]

# Size caps, checked before anything is built: a checkpoint's ``args.model`` is untrusted text,
# and ``enc_depth=1000000000`` must fail in microseconds, not after building a billion blocks.
# Every official model is far inside them (ViT-L: width 1024, depth 24, patch 16, ratio 4).
#: Most blocks an encoder or a decoder may have.
MAX_DEPTH = 64
#: Widest embedding, DPT level or DPT fusion width.
MAX_WIDTH = 4096
#: Largest patch side.
MAX_PATCH = 64
#: Largest MLP hidden width as a multiple of the block width.
MAX_MLP_RATIO = 16
#: Widest MASt3R local descriptor (``pts3d+desc<N>``).
MAX_DESC_DIM = 1024


class ModelConfigError(RecipeError):
    """A model configuration value breaks a rule: names the key, the value and the rule.

    A subclass of :class:`RecipeError` because a model config is part of a finetuning recipe,
    so the CLI reports it the same way and ``with_path`` can name the recipe file.
    """


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a CroCo/DUSt3R/MASt3R pair model.

    Field names and meanings follow the official constructor keywords (§1.2) so that a config
    maps one to one onto an ``args.model`` string. Defaults are the 512 ViT-L values; the
    official *constructor* defaults (used when parsing a string) live in ``_OFFICIAL_DEFAULTS``.
    """

    arch: str = ARCH_DUST3R
    """Official class name: ``AsymmetricCroCo3DStereo`` (DUSt3R) or ``AsymmetricMASt3R``."""
    img_size: tuple[int, int] = (512, 512)
    """Nominal training size (H, W); with RoPE it only has to be a multiple of ``patch_size``."""
    patch_size: int = 16
    """Side of the square patches of the conv patch embedding."""
    mask_ratio: float = 0.9
    """CroCo pretraining mask ratio; unused by the pair model, kept for the string."""
    enc_embed_dim: int = 1024
    """Width of the shared ViT encoder."""
    enc_depth: int = 24
    """Number of encoder blocks."""
    enc_num_heads: int = 16
    """Encoder attention heads; head dim = enc_embed_dim / enc_num_heads, a multiple of 4."""
    dec_embed_dim: int = 768
    """Width of both decoders."""
    dec_depth: int = 12
    """Number of blocks in each decoder."""
    dec_num_heads: int = 12
    """Decoder attention heads; head dim must be a multiple of 4 (RoPE 2D)."""
    mlp_ratio: float = 4
    """MLP hidden width as a multiple of the block width."""
    norm_im2_in_dec: bool = True
    """Whether decoder blocks normalise the other view's tokens (``norm_y``)."""
    pos_embed: str = "RoPE100"
    """Positional encoding; only ``RoPE<base>`` (2D rotary) is supported."""
    output_mode: str = "pts3d"
    """``pts3d`` (DUSt3R) or ``pts3d+desc<N>`` (MASt3R, N-dim local descriptors)."""
    head_type: str = "dpt"
    """``dpt`` (DUSt3R) or ``catmlp+dpt`` (MASt3R)."""
    depth_mode: Mode = ("exp", -INF, INF)
    """Point post-processing (mode, vmin, vmax); mode in linear/square/exp, unbounded only."""
    conf_mode: Mode | None = ("exp", 1, INF)
    """Confidence post-processing (mode, vmin, vmax), mode exp or sigmoid; None: no confidence."""
    freeze: str = "none"
    """Parameters frozen at construction: none, mask or encoder."""
    landscape_only: bool = True
    """Official flag; our heads handle portrait and landscape samples either way."""
    patch_embed_cls: str = "ManyAR_PatchEmbed"
    """Official patch-embed class name; both names behave the same here (see network.py)."""
    desc_mode: str = "norm"
    """MASt3R descriptor post-processing; only ``norm`` (L2 normalisation)."""
    two_confs: bool = False
    """MASt3R: whether the local-feature head predicts its own descriptor confidence."""
    desc_conf_mode: Mode | None = None
    """MASt3R descriptor-confidence post-processing, e.g. ('exp', 0, inf)."""
    dpt_feature_dim: int = 256
    """surgical3d extension: DPT fusion width (official: 256)."""
    dpt_last_dim: int = 128
    """surgical3d extension: width of the DPT head's last hidden conv (official: 128)."""
    dpt_layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)
    """surgical3d extension: widths of the four reassembled DPT levels (official defaults)."""

    def __post_init__(self) -> None:
        for name in ("img_size", "dpt_layer_dims", "depth_mode", "conf_mode", "desc_conf_mode"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        if isinstance(self.img_size, int):
            object.__setattr__(self, "img_size", (self.img_size, self.img_size))
        _validate(self)

    @property
    def is_mast3r(self) -> bool:
        """True for the MASt3R architecture (local-feature heads)."""
        return self.arch == ARCH_MAST3R

    @property
    def local_feat_dim(self) -> int:
        """Descriptor width N of ``output_mode='pts3d+descN'``; 0 for DUSt3R."""
        if not self.output_mode.startswith("pts3d+desc"):
            return 0
        return int(self.output_mode[len("pts3d+desc") :])

    @property
    def rope_base(self) -> float:
        """Frequency base of the 2D RoPE, e.g. 100 for ``RoPE100``."""
        return float(self.pos_embed[len("RoPE") :])

    @property
    def hooks(self) -> tuple[int, int, int, int]:
        """Indices into the 1 + dec_depth token list read by the DPT heads (§3.1)."""
        depth = self.dec_depth
        return (0, depth * 2 // 4, depth * 3 // 4, depth)

    def replace(self, **overrides: Any) -> ModelConfig:
        """A copy with some fields changed; unknown names raise ModelConfigError."""
        _check_field_names(overrides)
        return dataclasses.replace(self, **overrides)


_FIELD_NAMES = tuple(f.name for f in dataclasses.fields(ModelConfig))


def _check_field_names(values: Mapping[str, Any]) -> None:
    for key in values:
        if key not in _FIELD_NAMES:
            raise ModelConfigError(key, values[key], f"unknown model config field; known: {', '.join(_FIELD_NAMES)}")


def _check_mode(key: str, value: Any, allowed: tuple[str, ...], optional: bool) -> None:
    if value is None and optional:
        return
    ok = (
        isinstance(value, tuple)
        and len(value) == 3
        and value[0] in allowed
        and all(isinstance(v, int | float) for v in value[1:])
    )
    if not ok:
        raise ModelConfigError(key, value, f"must be (mode, vmin, vmax) with mode in {allowed}")


_INT_FIELDS = (
    "patch_size",
    "enc_embed_dim",
    "enc_depth",
    "enc_num_heads",
    "dec_embed_dim",
    "dec_depth",
    "dec_num_heads",
    "dpt_feature_dim",
    "dpt_last_dim",
)
_STR_FIELDS = ("arch", "pos_embed", "output_mode", "head_type", "freeze", "patch_embed_cls")
_BOOL_FIELDS = ("norm_im2_in_dec", "landscape_only", "two_confs")


def _check_types(cfg: ModelConfig) -> None:
    for name in _INT_FIELDS:
        value = getattr(cfg, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ModelConfigError(name, value, "must be a positive integer")
    for name in _STR_FIELDS:
        if not isinstance(getattr(cfg, name), str):
            raise ModelConfigError(name, getattr(cfg, name), "must be a string")
    for name in _BOOL_FIELDS:
        if not isinstance(getattr(cfg, name), bool):
            raise ModelConfigError(name, getattr(cfg, name), "must be True or False")
    ratio = cfg.mlp_ratio
    if not isinstance(ratio, int | float) or isinstance(ratio, bool) or not math.isfinite(ratio) or ratio <= 0:
        raise ModelConfigError("mlp_ratio", ratio, "must be a positive number")
    size = cfg.img_size
    if not (isinstance(size, tuple) and len(size) == 2 and all(isinstance(v, int) for v in size)):
        raise ModelConfigError("img_size", size, "must be an int or a pair of ints")
    dims = cfg.dpt_layer_dims
    if not (
        isinstance(dims, tuple) and len(dims) == 4 and all(isinstance(v, int) and not isinstance(v, bool) for v in dims)
    ):
        raise ModelConfigError("dpt_layer_dims", dims, "must be 4 integers")
    if any(v < 1 for v in dims):
        raise ModelConfigError("dpt_layer_dims", dims, "must be positive")


def _check_sizes(cfg: ModelConfig) -> None:
    """Every size within the caps (MAX_DEPTH, MAX_WIDTH, ...), so nothing huge is ever built."""
    caps = {
        "enc_depth": MAX_DEPTH,
        "dec_depth": MAX_DEPTH,
        "enc_embed_dim": MAX_WIDTH,
        "dec_embed_dim": MAX_WIDTH,
        "dpt_feature_dim": MAX_WIDTH,
        "dpt_last_dim": MAX_WIDTH,
        "patch_size": MAX_PATCH,
        "mlp_ratio": MAX_MLP_RATIO,
    }
    for name, cap in caps.items():
        if getattr(cfg, name) > cap:
            raise ModelConfigError(name, getattr(cfg, name), f"must be at most {cap}")
    if max(cfg.dpt_layer_dims) > MAX_WIDTH:
        raise ModelConfigError("dpt_layer_dims", cfg.dpt_layer_dims, f"must each be at most {MAX_WIDTH}")
    for key in ("enc", "dec"):
        dim, heads = getattr(cfg, f"{key}_embed_dim"), getattr(cfg, f"{key}_num_heads")
        if dim % heads:
            raise ModelConfigError(f"{key}_num_heads", heads, f"must divide {key}_embed_dim {dim}")


def _validate(cfg: ModelConfig) -> None:
    """Reject configurations the official code would not build, or that we do not support."""
    _check_types(cfg)
    _check_sizes(cfg)
    if cfg.arch not in KNOWN_ARCHS:
        raise ModelConfigError("arch", cfg.arch, f"must be one of {', '.join(KNOWN_ARCHS)}")
    if not cfg.pos_embed.startswith("RoPE"):
        raise ModelConfigError("pos_embed", cfg.pos_embed, "only 'RoPE<base>' is supported")
    try:
        _ = cfg.rope_base
    except ValueError as err:
        raise ModelConfigError("pos_embed", cfg.pos_embed, "base must be a number") from err
    for key in ("enc", "dec"):
        dim, heads = getattr(cfg, f"{key}_embed_dim"), getattr(cfg, f"{key}_num_heads")
        if (dim // heads) % 4:  # heads divide the width: checked with the sizes
            raise ModelConfigError(f"{key}_num_heads", heads, f"{key}_embed_dim {dim} / heads must be a multiple of 4")
    if cfg.img_size[0] % cfg.patch_size or cfg.img_size[1] % cfg.patch_size:
        raise ModelConfigError("img_size", cfg.img_size, f"must be multiples of {cfg.patch_size}")
    if cfg.head_type == "dpt":
        if cfg.output_mode != "pts3d":
            raise ModelConfigError("output_mode", cfg.output_mode, "head_type 'dpt' needs 'pts3d'")
    elif cfg.head_type == "catmlp+dpt":
        if not cfg.is_mast3r:
            raise ModelConfigError("head_type", cfg.head_type, f"needs arch {ARCH_MAST3R}")
        if not cfg.output_mode.startswith("pts3d+desc") or not cfg.output_mode[10:].isdigit():
            raise ModelConfigError("output_mode", cfg.output_mode, "head_type 'catmlp+dpt' needs 'pts3d+desc<N>'")
        if not 1 <= cfg.local_feat_dim <= MAX_DESC_DIM:
            raise ModelConfigError("output_mode", cfg.output_mode, f"descriptor width must be 1 to {MAX_DESC_DIM}")
    else:
        raise ModelConfigError("head_type", cfg.head_type, "supported: 'dpt', 'catmlp+dpt'")
    _check_mode("depth_mode", cfg.depth_mode, ("linear", "square", "exp"), optional=False)
    if cfg.depth_mode[1:] != (-INF, INF):
        raise ModelConfigError("depth_mode", cfg.depth_mode, "only unbounded modes are supported")
    _check_mode("conf_mode", cfg.conf_mode, ("exp", "sigmoid"), optional=True)
    if cfg.freeze not in ("none", "mask", "encoder"):
        raise ModelConfigError("freeze", cfg.freeze, "must be one of none, mask, encoder")
    if cfg.is_mast3r:
        if cfg.desc_mode != "norm":
            raise ModelConfigError("desc_mode", cfg.desc_mode, "only 'norm' is supported")
        if cfg.two_confs:
            _check_mode("desc_conf_mode", cfg.desc_conf_mode, ("exp", "sigmoid"), optional=False)
        elif cfg.conf_mode is None:
            raise ModelConfigError("two_confs", False, "needs conf_mode to copy the confidence")


# --------------------------------------------------------------------------------------------
# Presets (STYLE rule 4: variants by name through a small registry)

_PRESETS: dict[str, Callable[[], ModelConfig]] = {}


def register_preset(name: str) -> Callable[[Callable[[], ModelConfig]], Callable[[], ModelConfig]]:
    """Decorator registering a zero-argument function that returns a preset's config."""

    def decorator(fn: Callable[[], ModelConfig]) -> Callable[[], ModelConfig]:
        if name in _PRESETS:
            raise ValueError(f"model preset {name!r} is already registered")
        _PRESETS[name] = fn
        return fn

    return decorator


def preset_names() -> tuple[str, ...]:
    """Names of the registered presets, sorted."""
    return tuple(sorted(_PRESETS))


def preset_config(name: str, **overrides: Any) -> ModelConfig:
    """The config of preset ``name`` with ``overrides`` applied; unknown names list known ones."""
    if name not in _PRESETS:
        known = ", ".join(preset_names())
        raise ModelConfigError("model.preset", name, f"unknown model preset; known: {known}")
    return _PRESETS[name]().replace(**overrides)


@register_preset("dust3r-vitl-512-dpt")
def _dust3r_vitl_512_dpt() -> ModelConfig:
    # DUSt3R_ViTLarge_BaseDecoder_512_dpt (§1.2); every dataclass default is this model's value.
    return ModelConfig()


@register_preset("mast3r-vitl-512")
def _mast3r_vitl_512() -> ModelConfig:
    # MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric (§1.2).
    return ModelConfig(
        arch=ARCH_MAST3R,
        head_type="catmlp+dpt",
        output_mode="pts3d+desc24",
        two_confs=True,
        desc_conf_mode=("exp", 0, INF),
    )


@register_preset("tiny")
def _tiny() -> ModelConfig:
    # The MASt3R architecture at toy width for CPU tests: 4 decoder layers so the DPT hooks
    # (0, 2, 3, 4) are distinct, like the (0, 6, 9, 12) of the 12-layer decoder.
    return ModelConfig(
        arch=ARCH_MAST3R,
        img_size=(64, 64),
        enc_embed_dim=64,
        enc_depth=2,
        enc_num_heads=2,
        dec_embed_dim=48,
        dec_depth=4,
        dec_num_heads=3,
        head_type="catmlp+dpt",
        output_mode="pts3d+desc24",
        two_confs=True,
        desc_conf_mode=("exp", 0, INF),
        dpt_feature_dim=32,
        dpt_last_dim=16,
        dpt_layer_dims=(16, 24, 32, 48),
    )


@register_preset("tiny-wide")
def _tiny_wide() -> ModelConfig:
    # The CPU finetuning recipe's model (recipes/finetune/tiny_cpu.toml): the tiny DPT heads (their
    # full-resolution convolutions are most of a CPU step) behind a 3x wider, 2x deeper encoder
    # and a wider decoder, which cost little at the few tokens of a 128x96 crop; 8-dim local
    # descriptors, since the recipe trains no matching loss (24 would triple the MLP's output).
    return _tiny().replace(
        enc_embed_dim=192,
        enc_depth=4,
        enc_num_heads=4,
        dec_embed_dim=128,
        dec_num_heads=4,
        output_mode="pts3d+desc8",
    )


# --------------------------------------------------------------------------------------------
# The official constructor string

# Official constructor defaults (croco CroCoNet, dust3r AsymmetricCroCo3DStereo, mast3r
# AsymmetricMASt3R): what a keyword left out of an ``args.model`` string means.
_OFFICIAL_DEFAULTS: dict[str, Any] = {
    "img_size": (224, 224),
    "patch_size": 16,
    "mask_ratio": 0.9,
    "enc_embed_dim": 768,
    "enc_depth": 12,
    "enc_num_heads": 12,
    "dec_embed_dim": 512,
    "dec_depth": 8,
    "dec_num_heads": 16,
    "mlp_ratio": 4,
    "norm_im2_in_dec": True,
    "pos_embed": "cosine",
    "output_mode": "pts3d",
    "head_type": "linear",
    "depth_mode": ("exp", -INF, INF),
    "conf_mode": ("exp", 1, INF),
    "freeze": "none",
    "landscape_only": True,
    "patch_embed_cls": "PatchEmbedDust3R",
}
_MAST3R_DEFAULTS: dict[str, Any] = {"desc_mode": "norm", "two_confs": False, "desc_conf_mode": None}
_EXTENSION_FIELDS = ("dpt_feature_dim", "dpt_last_dim", "dpt_layer_dims")
# Written in the order of the README training commands, then anything non-default.
_ALWAYS_WRITTEN = (
    "pos_embed",
    "patch_embed_cls",
    "img_size",
    "head_type",
    "output_mode",
    "depth_mode",
    "conf_mode",
    "enc_embed_dim",
    "enc_depth",
    "enc_num_heads",
    "dec_embed_dim",
    "dec_depth",
    "dec_num_heads",
)
_MAST3R_ALWAYS_WRITTEN = ("two_confs", "desc_conf_mode")
_NAMED_CONSTANTS = {"inf": INF, "nan": math.nan, "True": True, "False": False, "None": None}
_INF_MODULES = ("np", "numpy", "math", "torch")


def _literal(node: ast.AST, text: str) -> Any:
    """Evaluate a literal AST node: numbers, strings, bools, None, inf, tuples/lists, float('x')."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name) and node.id in _NAMED_CONSTANTS:
        return _NAMED_CONSTANTS[node.id]
    # np.inf, math.inf, torch.inf: the official scripts import inf from various places. Only
    # on those module names: ``x().inf`` is a call, however harmless its attribute looks.
    if (
        isinstance(node, ast.Attribute)
        and node.attr in ("inf", "nan")
        and isinstance(node.value, ast.Name)
        and node.value.id in _INF_MODULES
    ):
        return _NAMED_CONSTANTS[node.attr]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        value = _literal(node.operand, text)
        if isinstance(value, int | float) and not isinstance(value, bool):
            return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.Tuple | ast.List):
        return tuple(_literal(elt, text) for elt in node.elts)
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id in ("float", "int")
        and len(node.args) == 1
        and not node.keywords
    ):
        arg = _literal(node.args[0], text)
        return float(arg) if node.func.id == "float" else int(arg)
    raise ValueError(f"not a literal: {ast.get_source_segment(text, node) or ast.dump(node)}")


def parse_model_string(text: str) -> ModelConfig:
    """Parse an official ``args.model`` constructor call into a ModelConfig, without ``eval``.

    ``text`` is e.g. ``"AsymmetricMASt3R(pos_embed='RoPE100', ..., two_confs=True)"``: one call
    of a known class with literal keyword arguments (``inf``/``-inf`` allowed). Keywords left out
    take the official constructor defaults. Raises ModelConfigError on anything else.
    """
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as err:
        raise ModelConfigError("args.model", text, f"not a constructor call: {err.msg}") from err
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
        raise ModelConfigError("args.model", text, "must be a call like AsymmetricMASt3R(...)")
    arch = call.func.id
    if arch not in KNOWN_ARCHS:
        known = ", ".join(KNOWN_ARCHS)
        raise ModelConfigError("args.model", arch, f"unknown model class; known: {known}")
    if call.args:
        raise ModelConfigError("args.model", text, "positional arguments are not supported")
    values: dict[str, Any] = dict(_OFFICIAL_DEFAULTS)
    if arch == ARCH_MAST3R:
        values.update(_MAST3R_DEFAULTS)
    allowed = set(values) | set(_EXTENSION_FIELDS)
    for kw in call.keywords:
        if kw.arg is None:
            raise ModelConfigError("args.model", text, "**kwargs are not supported")
        if kw.arg not in allowed:
            raise ModelConfigError(
                f"args.model.{kw.arg}",
                ast.get_source_segment(text, kw.value),
                f"unknown keyword of {arch}; known: {', '.join(sorted(allowed))}",
            )
        try:
            values[kw.arg] = _literal(kw.value, text)
        except ValueError as err:
            raise ModelConfigError(f"args.model.{kw.arg}", ast.get_source_segment(text, kw.value), str(err)) from err
    return ModelConfig(arch=arch, **values)


def _format_value(value: Any) -> str:
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, tuple):
        inner = ", ".join(_format_value(v) for v in value)
        return f"({inner},)" if len(value) == 1 else f"({inner})"
    return repr(value)


def format_model_string(cfg: ModelConfig) -> str:
    """The official ``args.model`` string for ``cfg``; ``parse_model_string`` inverts it.

    Official-valued configs give the README form (§1.2). Fields that differ from the official
    constructor defaults are appended; the surgical3d DPT-width extensions are written only when
    they differ from the official widths (the official loader then fails loudly, as it should,
    because it cannot build those widths).
    """
    official = dict(_OFFICIAL_DEFAULTS)
    written = list(_ALWAYS_WRITTEN)
    if cfg.is_mast3r:
        official.update(_MAST3R_DEFAULTS)
        written += _MAST3R_ALWAYS_WRITTEN
    extension_defaults = {f.name: f.default for f in dataclasses.fields(ModelConfig)}
    for name in official:
        if name not in written and getattr(cfg, name) != official[name]:
            written.append(name)
    for name in _EXTENSION_FIELDS:
        if getattr(cfg, name) != extension_defaults[name]:
            written.append(name)
    args = ", ".join(f"{name}={_format_value(getattr(cfg, name))}" for name in written)
    return f"{cfg.arch}({args})"
