"""Read and write VGGT checkpoints in the official layout: the plain state dict of ``VGGT()``.

Accepted inputs: the official ``model.pt`` (``torch.load(weights_only=True)`` gives the state
dict), a ``{'model': state dict}`` wrapper, or a ``.safetensors`` file. The official file holds
the 394 ``track_head.*`` entries of a head this package does not implement; they are dropped
by that prefix (``TRACK_HEAD_PREFIX``) and every other key is loaded strictly: a missing or
unexpected key, or a shape that differs from the architecture, is an error, never skipped.
The architecture is the given config, else the one the tensor shapes describe.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..._deps import require_package
from ...errors import CheckpointError
from ..checkpoint_files import check_finite, read_safetensors, read_torch, sniff_format
from ..config import ModelConfigError
from .config import DINO_VARIANTS, VGGTConfig, vggt_preset_config, vggt_preset_names
from .network import VGGT

logger = logging.getLogger(__name__)

#: Keys of the official track head, dropped at load (VGGT.md §2: exactly 394 entries in VGGT-1B).
TRACK_HEAD_PREFIX = "track_head."
#: The official ``dpt_layers`` of the 24-pair aggregator (not recorded in any weight shape).
OFFICIAL_DPT_LAYERS = (4, 11, 17, 23)
#: The aggregator depth those taps belong to.
OFFICIAL_DEPTH = 24
_DPT_HEADS = ("point_head", "depth_head")
_AGG = "aggregator."
#: A key only VGGT state dicts have.
VGGT_MARKER_KEY = "aggregator.camera_token"
_DINO = "aggregator.patch_embed."


@dataclass(frozen=True)
class LoadedVGGTCheckpoint:
    """What :func:`load_vggt_checkpoint` returns (the fields of ``model.LoadedCheckpoint``).

    ``model`` is on the requested device in eval mode. Loading is strict, so ``missing_keys``
    and ``unexpected_keys`` are always empty; ``dropped_keys`` are the file's ``track_head.*``
    entries. ``config_source`` is 'given', 'preset <name>' or 'state-dict shapes'.
    """

    model: VGGT
    config: VGGTConfig
    missing_keys: tuple[str, ...]
    unexpected_keys: tuple[str, ...]
    config_source: str
    dropped_keys: tuple[str, ...] = ()
    args: None = None


# --------------------------------------------------------------------------------------------
# Architecture from shapes


def _shape(state: Mapping[str, Tensor], key: str, ndim: int) -> list[int] | None:
    value = state.get(key)
    if value is None:
        return None
    if value.ndim != ndim:
        raise ValueError(f"{key} has shape {list(value.shape)}, expected {ndim} dimensions")
    return list(value.shape)


def _block_count(state: Mapping[str, Tensor], prefix: str) -> tuple[int, str] | None:
    """(1 + the highest N of the ``prefix.N.*`` keys, the key it comes from), or None."""
    best: tuple[int, str] | None = None
    pattern = re.compile(re.escape(prefix) + r"\.([^.]+)\.")
    for key in state:
        match = pattern.match(key)
        if match is None:
            continue
        if not match[1].isdecimal():
            raise ValueError(f"{key}: block index {match[1]!r} is not an integer")
        index = int(match[1])
        if best is None or index + 1 > best[0]:
            best = (index + 1, key)
    return best


def _architecture_evidence(state: Mapping[str, Tensor]) -> list[tuple[str, Any, str]]:
    """What the weights fix: (config field, value, the key and shape it comes from).

    Depths from the highest block index, widths from weight shapes, the image size from the
    positional grid, the heads' presence from key prefixes. Reads shapes and names only.
    ValueError on a malformed key or shape.
    """
    facts: list[tuple[str, Any, str]] = []
    camera = _shape(state, _AGG + "camera_token", 4)
    if camera is not None:
        facts.append(("embed_dim", camera[3], f"{_AGG}camera_token {camera}"))
    registers = _shape(state, _AGG + "register_token", 4)
    if registers is not None:
        facts.append(("num_register_tokens", registers[2], f"{_AGG}register_token {registers}"))
    proj = _shape(state, _DINO + "patch_embed.proj.weight", 4)
    if proj is not None:
        where = f"{_DINO}patch_embed.proj.weight {proj}"
        facts.append(("patch_size", proj[3], where))
        facts.append(("dino_embed_dim", proj[0], where))
        pos = _shape(state, _DINO + "pos_embed", 3)
        if pos is not None:
            side = round((pos[1] - 1) ** 0.5) if pos[1] > 1 else 0
            if side * side != pos[1] - 1:
                raise ValueError(f"{_DINO}pos_embed {pos}: {pos[1] - 1} grid entries are not a square number")
            facts.append(("img_size", side * proj[3], f"{_DINO}pos_embed {pos} with patch {proj[3]}"))
    q_norm = _shape(state, _AGG + "frame_blocks.0.attn.q_norm.weight", 1)
    if q_norm is not None and camera is not None and q_norm[0] and camera[3] % q_norm[0] == 0:
        facts.append(("num_heads", camera[3] // q_norm[0], f"{_AGG}frame_blocks.0.attn.q_norm.weight {q_norm}"))
    for prefix, field in (
        (_AGG + "frame_blocks", "depth"),
        (_AGG + "global_blocks", "depth"),
        (_DINO + "blocks", "dino_depth"),
        ("camera_head.trunk", "camera_trunk_depth"),
    ):
        found = _block_count(state, prefix)
        if found is not None:
            facts.append((field, found[0], f"the highest block index in {found[1]}"))
    for head in _DPT_HEADS:
        rn = _shape(state, f"{head}.scratch.layer1_rn.weight", 4)
        if rn is not None:
            facts.append(("dpt_features", rn[0], f"{head}.scratch.layer1_rn.weight {rn}"))
        widths = [_shape(state, f"{head}.projects.{k}.weight", 4) for k in range(4)]
        if all(w is not None for w in widths):
            facts.append(
                (
                    "dpt_out_channels",
                    tuple(w[0] for w in widths if w),
                    f"{head}.projects.0-3.weight {[w[0] for w in widths if w]}",
                )
            )
    for field, prefix in (
        ("enable_camera", "camera_head."),
        ("enable_point", "point_head."),
        ("enable_depth", "depth_head."),
    ):
        present = any(k.startswith(prefix) for k in state)
        facts.append((field, present, f"{'a' if present else 'no'} {prefix}* key"))
    return facts


def infer_vggt_config(state: Mapping[str, Tensor]) -> tuple[VGGTConfig, str]:
    """The architecture a VGGT state dict (track head already dropped) describes, and its source.

    A registered preset whose shape-fixed fields all agree wins ('preset <name>'): it also
    supplies what shapes cannot (the DINO and camera head counts, ``dpt_layers``). Otherwise
    ('state-dict shapes') the DINO heads come from the official variant of that width and
    depth (else head dim 64), the camera heads equal the aggregator's (both 16 officially) and
    ``dpt_layers`` is the official (4, 11, 17, 23), known only for depth 24. Raises ValueError
    when the shapes do not describe a VGGT, ModelConfigError when they break a config rule.
    """
    facts = _architecture_evidence(state)
    values: dict[str, Any] = {}
    for field, value, where in facts:
        if field in values and values[field] != value:
            raise ValueError(f"{where} gives {field} = {value!r}, another key gives {values[field]!r}")
        values[field] = value
    required = ("embed_dim", "num_register_tokens", "patch_size", "img_size", "num_heads", "depth", "dino_depth")
    absent = [name for name in required if name not in values]
    if absent:
        raise ValueError(f"no aggregator weights fix {', '.join(absent)} (is this a VGGT state dict?)")
    for name in vggt_preset_names():
        preset = vggt_preset_config(name)
        if all(getattr(preset, k) == v for k, v in values.items() if not k.startswith("enable_")):
            flags = {k: v for k, v in values.items() if k.startswith("enable_")}
            return preset.replace(**flags), f"preset {name}"
    dino = (values["dino_embed_dim"], values["dino_depth"])
    values.setdefault("dino_num_heads", DINO_VARIANTS.get(dino, max(1, dino[0] // 64)))
    values.setdefault("camera_num_heads", values["num_heads"])
    official_depth = values["depth"] == OFFICIAL_DEPTH
    # Sizes first (caps, divisibility), so a hostile size is reported as such; then the taps.
    cfg = VGGTConfig(**values, dpt_layers=OFFICIAL_DPT_LAYERS if official_depth else (0, 0, 0, 0))
    if not official_depth:
        raise ValueError(f"cannot infer dpt_layers for an aggregator of depth {values['depth']}: pass a config")
    logger.warning("VGGT head counts and DPT taps assumed from the official model: %s", cfg)
    return cfg, "state-dict shapes"


def _check_fits(cfg: VGGTConfig, state: Mapping[str, Tensor], path: Path) -> None:
    """Refuse a given config the weights contradict, before anything is built."""
    try:
        facts = _architecture_evidence(state)
    except ValueError as err:
        raise CheckpointError(path, str(err)) from err
    for field, actual, where in facts:
        requested = getattr(cfg, field)
        if requested != actual:
            raise CheckpointError(
                path, f"config.{field} = {requested!r} does not match the weights: {where} gives {actual!r}"
            )


# --------------------------------------------------------------------------------------------
# Public entry points


def _read_state(path: Path) -> dict[str, Tensor]:
    if sniff_format(path) == "safetensors":
        state, _ = read_safetensors(path)
    else:
        state, _, _ = read_torch(path, weights_only=True)
    for prefix in ("module.", "_orig_mod."):
        if state and all(k.startswith(prefix) for k in state):
            state = {k[len(prefix) :]: v for k, v in state.items()}
    return state


def load_vggt_checkpoint(
    path: str | Path, config: VGGTConfig | None = None, device: str | torch.device = "cpu"
) -> LoadedVGGTCheckpoint:
    """Build the VGGT a checkpoint describes and load its weights strictly.

    ``path``: the official ``model.pt`` (a plain state dict), a ``{'model': ...}`` wrapper or a
    ``.safetensors`` file. ``config`` fixes the architecture; otherwise it is inferred from the
    shapes (:func:`infer_vggt_config`). The ``track_head.*`` entries are dropped; any other
    difference between the file and the architecture raises CheckpointError naming the file,
    the key and both values. Sizes are validated (capped) and compared with the weights
    before anything is built; the model adopts the file's tensors (as float32).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    return load_vggt_state_dict(_read_state(path), path, config, device)


def is_vggt_state_dict(state: Mapping[str, Tensor]) -> bool:
    """Whether a state dict is VGGT's (it has the aggregator's camera token), for dispatching."""
    return VGGT_MARKER_KEY in state


def load_vggt_state_dict(
    state: Mapping[str, Tensor], path: str | Path, config: VGGTConfig | None = None, device: str | torch.device = "cpu"
) -> LoadedVGGTCheckpoint:
    """:func:`load_vggt_checkpoint` for a state dict already read from ``path`` (named in errors)."""
    path = Path(path)
    state = dict(state)
    dropped = tuple(k for k in state if k.startswith(TRACK_HEAD_PREFIX))
    if dropped:
        logger.info(
            "%s: dropping the %d %s* entries (track head not implemented)", path, len(dropped), TRACK_HEAD_PREFIX
        )
        state = {k: v for k, v in state.items() if not k.startswith(TRACK_HEAD_PREFIX)}
    if config is not None:
        cfg, source = config, "given"
        _check_fits(cfg, state, path)
    else:
        try:
            cfg, source = infer_vggt_config(state)
        except (ValueError, ModelConfigError) as err:
            raise CheckpointError(path, f"cannot infer the VGGT architecture: {err}") from err
    logger.info("%s: VGGT architecture from %s: %s", path, source, cfg)

    with torch.device("meta"):
        model = VGGT(cfg)
    expected = model.state_dict()
    for key, value in expected.items():
        if key in state and state[key].shape != value.shape:
            raise CheckpointError(
                path,
                f"{key} has shape {list(state[key].shape)} in the file, the architecture needs {list(value.shape)}",
            )
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys, e.g. {missing[:3]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys, e.g. {unexpected[:3]}")
        raise CheckpointError(path, f"does not match the VGGT architecture from {source}: " + "; ".join(parts))
    check_finite(state, list(expected), path)
    loadable = {k: (v.float() if v.is_floating_point() else v).to(device) for k, v in state.items()}
    model.load_state_dict(loadable, strict=True, assign=True)
    model.eval()
    return LoadedVGGTCheckpoint(model, cfg, (), (), source, dropped)


def save_vggt_checkpoint(model: VGGT, path: str | Path) -> Path:
    """Write ``model``'s plain state dict, the official ``model.pt`` layout (official key names).

    A ``.safetensors`` path writes the same tensors as safetensors. Written to a temporary
    name and renamed, so an interrupted save never leaves a truncated file (an existing file
    stays as it was). The official code reads the file with ``VGGT(enable_track=False)``
    and a strict ``load_state_dict``. Returns the path.
    """
    path = Path(path)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        if path.suffix == ".safetensors":
            require_package("safetensors", "safetensors")
            st_torch = require_package("safetensors.torch", "safetensors")
            st_torch.save_file(state, str(tmp), metadata={"format": "pt"})
        else:
            torch.save(state, tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; a checkpoint is as readable as any other file
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    logger.info("saved VGGT checkpoint %s (%d tensors)", path, len(state))
    return path
