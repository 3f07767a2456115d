"""Hostile and broken checkpoints: each is refused with one exact line naming the file and cause.

The files are made here, by hand (plain ``torch.save``, raw bytes, raw pickles); nothing is
patched. The size cases also assert that refusing costs almost nothing: a checkpoint's
``args.model`` and key names are untrusted input and must not make the loader build a huge model.
"""

from __future__ import annotations

import argparse
import math
import os
import pickle
import time
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from model_reference import TINY_LAYOUT, TINY_STRING, official_layout

from surgical3d.errors import CheckpointError
from surgical3d.model import load_checkpoint


class RunsShell:
    """Unpickles to ``os.system(command)``: what a malicious checkpoint carries."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self) -> tuple[Callable[[str], int], tuple[str]]:
        return (os.system, (self.command,))


def tiny_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """A tiny MASt3R state dict in the official layout, built by hand (no surgical3d writer)."""
    gen = torch.Generator().manual_seed(seed)
    state = {k: torch.randn(shape, generator=gen) for k, shape in official_layout(**TINY_LAYOUT).items()}
    for head in ("downstream_head1", "downstream_head2"):
        for i in range(4):  # one tensor under both names, as in the official files
            state[f"{head}.dpt.scratch.layer_rn.{i}.weight"] = state[f"{head}.dpt.scratch.layer{i + 1}_rn.weight"]
    return state


#: The keys that fix the architecture (patch, widths, depths, head type) and nothing else: what
#: a small hostile file carries. The tiny model's highest encoder / decoder indices are 1 and 3.
SKELETON = (
    "patch_embed.proj.weight",
    "enc_blocks.0.mlp.fc1.weight",
    "enc_blocks.1.norm1.weight",
    "decoder_embed.weight",
    "dec_blocks.3.norm1.weight",
    "downstream_head1.head_local_features.fc1.bias",
)


def skeleton_state() -> dict[str, torch.Tensor]:
    layout = official_layout(**TINY_LAYOUT)
    return {k: torch.zeros(layout[k]) for k in SKELETON}


def save(path: Path, state: dict, model: str | None = TINY_STRING) -> Path:
    obj: dict = {"model": state}
    if model is not None:
        obj["args"] = argparse.Namespace(model=model)
    torch.save(obj, path)
    return path


def refusal(path: Path, **kwargs: object) -> str:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, **kwargs)
    assert info.value.path == str(path)
    message = str(info.value)
    assert "\n" not in message
    return message


def refusal_cost(path: Path) -> tuple[str, float, int]:
    """The refusal's message, its wall time in seconds and its traced Python heap peak in bytes.

    Timed untraced (tracemalloc slows the unpickler tenfold), then traced for the peak: building
    modules is Python allocation, so a loader that started on a huge model would show here.
    """
    start = time.perf_counter()
    message = refusal(path)
    elapsed = time.perf_counter() - start
    tracemalloc.start()
    try:
        assert refusal(path) == message
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return message, elapsed, peak


# A billion blocks would take hours and terabytes; the refusal must be instant and small.
FAST_S = 2.0
SMALL_BYTES = 4 * 2**20


# --------------------------------------------------------------------------------------------
# Not a checkpoint at all


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.pth"
    path.write_bytes(b"")
    assert refusal(path) == f"{path}: empty file (0 bytes), not a checkpoint"


def test_truncated_zip(tmp_path: Path) -> None:
    whole = save(tmp_path / "whole.pth", tiny_state()).read_bytes()
    path = tmp_path / "truncated.pth"
    path.write_bytes(whole[: len(whole) // 2])  # an interrupted copy: no central directory
    assert refusal(path) == f"{path}: not a readable torch checkpoint: truncated or corrupt zip archive"


def test_zip_that_is_not_a_torch_archive(tmp_path: Path) -> None:
    path = tmp_path / "other.pth"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("readme.txt", "hello")
    message = refusal(path)
    assert message.startswith(f"{path}: not a readable torch checkpoint (")


@pytest.mark.parametrize(
    ("name", "data", "shown"),
    [
        ("text.pth", b"this is not a checkpoint at all", b"this is "),
        ("config.pth", b'{"model": "x"}', b'{"model"'),
        ("noext", b"\x00\x01\x02", b"\x00\x01\x02"),
    ],
)
def test_bytes_of_neither_format(tmp_path: Path, name: str, data: bytes, shown: bytes) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    assert refusal(path) == (
        f"{path}: neither a torch checkpoint (zip or pickle) nor a safetensors file (starts with {shown!r})"
    )


def test_pickle_that_ends_early(tmp_path: Path) -> None:
    path = tmp_path / "cut.pth"
    path.write_bytes(b"\x80\x02")
    assert refusal(path) == f"{path}: not a readable torch checkpoint (the file ends early)"


# --------------------------------------------------------------------------------------------
# Code in the file: never run


@pytest.mark.parametrize("container", ["zip", "legacy pickle"])
def test_pickle_importing_os_system_is_refused(tmp_path: Path, container: str) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pth"
    if container == "zip":
        torch.save({"model": tiny_state(), "args": RunsShell(f"touch {marker}")}, path)
    else:  # a bare pickle; no tensors, whose own globals the unpickler would meet first
        path.write_bytes(pickle.dumps({"model": {}, "args": RunsShell(f"touch {marker}")}, protocol=2))
    assert refusal(path) == (
        f"{path}: holds objects outside the weights-only allow-list (GLOBAL {os.system.__module__}.system); "
        "if you trust this file, load it with weights_only=False"
    )
    assert not marker.exists()


@pytest.mark.parametrize(
    ("model", "message"),
    [
        (
            "__import__('os').system('touch {marker}')",
            "args.model: args.model = \"__import__('os').system('touch {marker}')\": "
            "must be a call like AsymmetricMASt3R(...)",
        ),
        (
            TINY_STRING.replace("enc_depth=2", "enc_depth=__import__('os').system('touch {marker}')"),
            "args.model: args.model.enc_depth = \"__import__('os').system('touch {marker}')\": "
            "not a literal: __import__('os').system('touch {marker}')",
        ),
        (
            TINY_STRING.replace("enc_depth=2", "enc_depth=os.sep"),
            "args.model: args.model.enc_depth = 'os.sep': not a literal: os.sep",
        ),
        (
            TINY_STRING.replace("('exp', 0, inf)", "('exp', 0, open('{marker}', 'w').inf)"),
            "args.model: args.model.desc_conf_mode = \"('exp', 0, open('{marker}', 'w').inf)\": "
            "not a literal: open('{marker}', 'w').inf",
        ),
    ],
)
def test_args_model_code_is_never_evaluated(tmp_path: Path, model: str, message: str) -> None:
    marker = tmp_path / "pwned"
    path = save(tmp_path / "evil.pth", tiny_state(), model.format(marker=marker))
    assert refusal(path) == f"{path}: " + message.format(marker=marker)
    assert not marker.exists()


# --------------------------------------------------------------------------------------------
# Sizes: refused before anything is built


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("enc_depth=2", "enc_depth=1000000000", "args.model: enc_depth = 1000000000: must be at most 64"),
        (
            "dec_embed_dim=48",
            "dec_embed_dim=1000000000",
            "args.model: dec_embed_dim = 1000000000: must be at most 4096",
        ),
        (
            "enc_embed_dim=64",
            "enc_embed_dim=64, mlp_ratio=1e9",
            "args.model: mlp_ratio = 1000000000.0: must be at most 16",
        ),
        (
            "desc24",
            "desc1000000000",
            "args.model: output_mode = 'pts3d+desc1000000000': descriptor width must be 1 to 1024",
        ),
        ("enc_num_heads=2", "enc_num_heads=7", "args.model: enc_num_heads = 7: must divide enc_embed_dim 64"),
    ],
)
def test_huge_args_model_fails_fast(tmp_path: Path, old: str, new: str, message: str) -> None:
    path = save(tmp_path / "huge.pth", skeleton_state(), TINY_STRING.replace(old, new))
    got, elapsed, peak = refusal_cost(path)
    assert got == f"{path}: {message}"
    assert elapsed < FAST_S and peak < SMALL_BYTES, (elapsed, peak)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "enc_depth=2",
            "enc_depth=64",
            "args.model.enc_depth = 64 does not match the weights: the highest enc_blocks index 1 gives 2",
        ),
        (
            "dec_depth=4",
            "dec_depth=3",
            "args.model.dec_depth = 3 does not match the weights: the highest dec_blocks index 3 gives 4",
        ),
        (
            "enc_embed_dim=64, enc_depth=2, enc_num_heads=2",
            "enc_embed_dim=4096, enc_depth=2, enc_num_heads=64",
            "args.model.enc_embed_dim = 4096 does not match the weights: "
            "patch_embed.proj.weight [64, 3, 16, 16] gives 64",
        ),
        (
            "enc_embed_dim=64",
            "enc_embed_dim=64, mlp_ratio=16",
            "args.model.mlp_ratio = 16 does not match the weights: enc_blocks.0.mlp.fc1.weight [256, 64] gives 4",
        ),
        (
            "img_size=(64, 64)",
            "img_size=(64, 64), patch_size=32",
            "args.model.patch_size = 32 does not match the weights: patch_embed.proj.weight [64, 3, 16, 16] gives 16",
        ),
    ],
)
def test_args_model_contradicting_the_weights_is_refused_before_building(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    path = save(tmp_path / "lies.pth", skeleton_state(), TINY_STRING.replace(old, new))
    got, elapsed, peak = refusal_cost(path)
    assert got == f"{path}: {message}"
    assert elapsed < FAST_S and peak < SMALL_BYTES, (elapsed, peak)


def test_head_type_contradicting_the_weights(tmp_path: Path) -> None:
    dust3r = TINY_STRING.replace("AsymmetricMASt3R", "AsymmetricCroCo3DStereo").replace(
        "head_type='catmlp+dpt', output_mode='pts3d+desc24'", "head_type='dpt', output_mode='pts3d'"
    )
    dust3r = dust3r.replace(", two_confs=True, desc_conf_mode=('exp', 0, inf)", "")
    path = save(tmp_path / "heads.pth", tiny_state(), dust3r)
    assert refusal(path) == (
        f"{path}: args.model.head_type = 'dpt' does not match the weights: "
        "the key downstream_head1.head_local_features.fc1.bias gives 'catmlp+dpt'"
    )


def test_huge_block_index_in_the_keys_fails_fast(tmp_path: Path) -> None:
    state = skeleton_state()
    state["enc_blocks.1000000000.norm1.weight"] = torch.zeros(64)
    plain = tmp_path / "plain.pth"
    torch.save(state, plain)  # no args.model: the depth would come from the keys
    got, elapsed, peak = refusal_cost(plain)
    assert got == f"{plain}: cannot infer the architecture: enc_depth = 1000000001: must be at most 64"
    assert elapsed < FAST_S and peak < SMALL_BYTES, (elapsed, peak)
    described = save(tmp_path / "described.pth", state)
    got, elapsed, peak = refusal_cost(described)
    assert got == (
        f"{described}: args.model.enc_depth = 2 does not match the weights: "
        "the highest enc_blocks index 1000000000 gives 1000000001"
    )
    assert elapsed < FAST_S and peak < SMALL_BYTES, (elapsed, peak)


def test_small_file_naming_a_large_model_is_refused(tmp_path: Path) -> None:
    # Within every cap, matching every shape present, but nearly all weights absent: loading it
    # would allocate and randomly initialise the rest.
    layout = official_layout(**TINY_LAYOUT)
    kept = ("patch_embed.proj.weight", "patch_embed.proj.bias", "decoder_embed.weight", "decoder_embed.bias")
    state = {k: torch.zeros(layout[k]) for k in kept}
    path = save(tmp_path / "sparse.pth", state)
    total = sum(math.prod(shape) for shape in layout.values())
    provided = sum(math.prod(layout[k]) for k in kept) + math.prod(layout["mask_token"])  # mask_token: filled in
    assert refusal(path) == (
        f"{path}: the weights hold {provided} of the {total} parameter values AsymmetricMASt3R needs: "
        f"refusing to initialise the other {total - provided} at random"
    )


# --------------------------------------------------------------------------------------------
# Wrong, missing, unknown and non-finite tensors


def test_tensor_of_the_wrong_shape(tmp_path: Path) -> None:
    state = tiny_state()
    state["enc_blocks.1.attn.qkv.weight"] = torch.zeros(192, 32)
    path = save(tmp_path / "shape.pth", state)
    assert refusal(path) == (
        f"{path}: shapes do not fit AsymmetricMASt3R: enc_blocks.1.attn.qkv.weight: file [192, 32] vs model [192, 64]"
    )


def test_weight_of_the_wrong_rank(tmp_path: Path) -> None:
    state = tiny_state()
    state["patch_embed.proj.weight"] = torch.tensor(1.0)
    torch.save(state, tmp_path / "rank.pth")
    path = tmp_path / "rank.pth"
    assert refusal(path) == (
        f"{path}: cannot infer the architecture: patch_embed.proj.weight has shape [], expected 4 dimensions"
    )


def test_missing_required_key(tmp_path: Path) -> None:
    state = tiny_state()
    del state["decoder_embed.weight"]
    path = tmp_path / "missing.pth"
    torch.save(state, path)  # a plain state dict: the architecture must come from the shapes
    assert refusal(path) == (
        f"{path}: cannot infer the architecture: missing 'decoder_embed.weight', which every DUSt3R/MASt3R model has"
    )


def test_missing_keys_with_strict(tmp_path: Path) -> None:
    state = tiny_state()
    del state["enc_norm.bias"], state["dec_norm.weight"]
    path = save(tmp_path / "partial.pth", state)
    assert refusal(path, strict=True) == (
        f"{path}: missing keys ['enc_norm.bias', 'dec_norm.weight'], unexpected keys []"
    )


def test_unknown_keys_with_strict(tmp_path: Path) -> None:
    state = tiny_state()
    state["backdoor.weight"] = torch.zeros(3)
    state["enc_blocks.0.attn.extra"] = torch.zeros(2)
    path = save(tmp_path / "extra.pth", state)
    assert refusal(path, strict=True) == (
        f"{path}: missing keys [], unexpected keys ['backdoor.weight', 'enc_blocks.0.attn.extra']"
    )
    loaded = load_checkpoint(path)  # not strict: reported and ignored, like the official loader
    assert loaded.unexpected_keys == ("backdoor.weight", "enc_blocks.0.attn.extra")


def test_non_integer_block_index(tmp_path: Path) -> None:
    state = tiny_state()
    state["enc_blocks.x.norm1.weight"] = torch.zeros(64)
    path = save(tmp_path / "index.pth", state)
    assert refusal(path) == f"{path}: enc_blocks.x.norm1.weight: block index 'x' is not an integer"


def test_non_string_key(tmp_path: Path) -> None:
    state: dict = tiny_state()
    state[7] = torch.zeros(1)
    path = save(tmp_path / "intkey.pth", state)
    assert refusal(path) == f"{path}: state dict key 7 is not a string"


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_weight_is_refused(tmp_path: Path, bad: float) -> None:
    state = tiny_state()
    state["enc_norm.weight"] = torch.full((64,), bad)
    state["dec_blocks2.3.mlp.fc2.bias"][5] = bad
    path = save(tmp_path / "nan.pth", state)
    assert refusal(path) == f"{path}: enc_norm.weight holds 64 non-finite values (NaN or inf) of 64"
    state["enc_norm.weight"] = torch.ones(64)
    save(path, state)
    assert refusal(path) == f"{path}: dec_blocks2.3.mlp.fc2.bias holds 1 non-finite values (NaN or inf) of 48"


# --------------------------------------------------------------------------------------------
# safetensors


def test_safetensors_header_length_past_the_end(tmp_path: Path) -> None:
    path = tmp_path / "model.safetensors"
    path.write_bytes((2**63).to_bytes(8, "little") + b"{}")
    got, elapsed, peak = refusal_cost(path)
    assert got == f"{path}: safetensors header length {2**63} exceeds the 2 bytes after it"
    assert elapsed < FAST_S and peak < SMALL_BYTES, (elapsed, peak)


def test_safetensors_header_that_is_not_json(tmp_path: Path) -> None:
    path = tmp_path / "model.safetensors"
    path.write_bytes((5).to_bytes(8, "little") + b"{nope")
    assert refusal(path) == (
        f"{path}: safetensors header is not valid JSON "
        "(Expecting property name enclosed in double quotes: line 1 column 2 (char 1))"
    )


def test_safetensors_shorter_than_its_length_field(tmp_path: Path) -> None:
    path = tmp_path / "model.safetensors"
    path.write_bytes(b"\x01\x02\x03")
    assert refusal(path) == f"{path}: safetensors file of 3 bytes is shorter than its 8-byte header length"
