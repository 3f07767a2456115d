"""Checkpoints: official .pth layout round trips, aliases, dec_blocks2, plain and safetensors."""

from __future__ import annotations

import argparse
import logging
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from model_reference import (
    LISTINGS,
    TINY_LAYOUT,
    TINY_STRING,
    key_patterns,
    listing_order,
    official_args_model,
    official_layout,
    parse_listing,
)

from surgical3d.errors import CheckpointError
from surgical3d.model import (
    GeometryTransformer,
    build,
    format_model_string,
    load_checkpoint,
    parse_model_string,
    preset_config,
    save_checkpoint,
)


class NotAllowListed:
    """A pickled object outside torch's weights-only allow-list."""


def make_views(batch: int = 1) -> tuple[dict, dict]:
    gen = torch.Generator().manual_seed(11)
    shape = torch.tensor([[48, 64]] * batch)
    v1 = {"img": torch.rand(batch, 3, 48, 64, generator=gen) * 2 - 1, "true_shape": shape}
    v2 = {"img": torch.rand(batch, 3, 48, 64, generator=gen) * 2 - 1, "true_shape": shape}
    return v1, v2


def outputs(model: GeometryTransformer) -> dict[str, torch.Tensor]:
    with torch.inference_mode():
        res1, res2 = model.eval()(*make_views())
    return {f"1.{k}": v for k, v in res1.items()} | {f"2.{k}": v for k, v in res2.items()}


def assert_same_outputs(a: GeometryTransformer, b: GeometryTransformer) -> None:
    out_a, out_b = outputs(a), outputs(b)
    assert out_a.keys() == out_b.keys()
    for key in out_a:
        assert torch.equal(out_a[key], out_b[key]), key


@pytest.fixture(scope="module")
def tiny() -> GeometryTransformer:
    torch.manual_seed(0)
    model = build("tiny")
    # Make the two decoders differ, so a loader that copied dec_blocks over them would show.
    with torch.no_grad():
        for p in model.dec_blocks2.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return model.eval()


def official_dict(model: GeometryTransformer) -> dict:
    state = dict(model.state_dict())
    return {"model": state, "args": argparse.Namespace(model=format_model_string(model.config))}


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal dtype, shape and bytes (``torch.equal`` would call -0.0 == 0.0 and NaN != NaN)."""
    return (
        a.dtype == b.dtype
        and a.shape == b.shape
        and a.contiguous().numpy().tobytes() == b.contiguous().numpy().tobytes()
    )


# --------------------------------------------------------------------------------------------
# The official layout: vendored listings, a hand-written writer, the official strings


@pytest.mark.parametrize(
    ("listing", "desc"), [(LISTINGS["dust3r-vitl-512-dpt"], None), (LISTINGS["mast3r-vitl-512"], 24)]
)
def test_hand_written_layout_is_the_official_listing(listing: str, desc: int | None) -> None:
    # The test's own writer, checked against the facts before it is trusted below.
    expected, header = parse_listing(listing)
    layout = official_layout(desc=desc)
    assert layout == expected and len(layout) == header["n_keys"]
    assert key_patterns(list(layout)) == listing_order(listing)


@pytest.mark.parametrize("listing", sorted(LISTINGS.values()))
def test_official_string_builds_exactly_the_listed_state_dict(listing: str) -> None:
    cfg = parse_model_string(official_args_model(listing))
    with torch.device("meta"):
        state = GeometryTransformer(cfg).state_dict()
    expected, _ = parse_listing(listing)
    assert {k: tuple(v.shape) for k, v in state.items()} == expected
    assert key_patterns(list(state)) == listing_order(listing)


def test_saved_file_has_the_official_layout(tiny: GeometryTransformer, tmp_path: Path) -> None:
    path = save_checkpoint(tiny, tmp_path / "ckpt.pth", extra={"epoch": 7})
    raw = torch.load(path, map_location="cpu", weights_only=False)  # what official code does
    assert set(raw) == {"model", "args", "epoch"} and raw["epoch"] == 7
    assert isinstance(raw["args"], argparse.Namespace)
    assert raw["args"].model == TINY_STRING
    state = raw["model"]
    assert [(k, tuple(v.shape)) for k, v in state.items()] == list(official_layout(**TINY_LAYOUT).items())
    a = state["downstream_head2.dpt.scratch.layer_rn.1.weight"]
    b = state["downstream_head2.dpt.scratch.layer2_rn.weight"]
    assert a.untyped_storage().data_ptr() == b.untyped_storage().data_ptr()
    assert not list(tmp_path.glob("*.tmp"))


def test_file_from_an_independent_writer_loads_every_value(tmp_path: Path) -> None:
    # Plain torch.save of the official dict, tensors drawn here: nothing of surgical3d writes it.
    gen = torch.Generator().manual_seed(21)
    state = {k: torch.randn(shape, generator=gen) for k, shape in official_layout(**TINY_LAYOUT).items()}
    for head in ("downstream_head1", "downstream_head2"):
        for i in range(4):  # the official files alias these two names to one tensor
            state[f"{head}.dpt.scratch.layer_rn.{i}.weight"] = state[f"{head}.dpt.scratch.layer{i + 1}_rn.weight"]
    path = tmp_path / "official.pth"
    torch.save({"model": state, "args": argparse.Namespace(model=TINY_STRING, lr=1e-4), "epoch": 3}, path)
    loaded = load_checkpoint(path)
    assert loaded.config == preset_config("tiny") and loaded.config_source == "args.model"
    assert loaded.missing_keys == () and loaded.unexpected_keys == ()
    assert loaded.args is not None and loaded.args.lr == 1e-4
    got = loaded.model.state_dict()
    assert list(got) == list(state)
    for key, value in state.items():
        assert same_bits(got[key], value), key
    # The values land in the modules the names say: spot-check two by attribute path.
    assert same_bits(loaded.model.enc_blocks[1].attn.qkv.weight.detach(), state["enc_blocks.1.attn.qkv.weight"])
    assert same_bits(
        loaded.model.downstream_head2.head_local_features.fc2.bias.detach(),
        state["downstream_head2.head_local_features.fc2.bias"],
    )


def test_save_load_round_trip_is_bit_exact(tiny: GeometryTransformer, tmp_path: Path) -> None:
    path = save_checkpoint(tiny, tmp_path / "ckpt.pth", args={"lr": 1e-4}, extra={"epoch": 3})
    loaded = load_checkpoint(path)
    assert loaded.config == preset_config("tiny") and loaded.config_source == "args.model"
    assert loaded.missing_keys == () and loaded.unexpected_keys == ()
    assert loaded.args is not None and loaded.args.lr == 1e-4
    assert not loaded.model.training
    original, back = tiny.state_dict(), loaded.model.state_dict()
    assert list(back) == list(original)
    for key, value in original.items():
        assert same_bits(value, back[key]), key
    assert_same_outputs(tiny, loaded.model)
    # Saving the loaded model again writes the same tensors, bit for bit.
    again = torch.load(save_checkpoint(loaded.model, tmp_path / "again.pth"), weights_only=False)["model"]
    first = torch.load(path, weights_only=False)["model"]
    assert list(again) == list(first)
    for key, value in first.items():
        assert same_bits(value, again[key]), key


@pytest.mark.parametrize("alias", [r"\.scratch\.layer_rn\.\d\.", r"\.scratch\.layer\d_rn\."])
def test_aliases_removed_load_the_same(tiny: GeometryTransformer, tmp_path: Path, alias: str) -> None:
    ckpt = official_dict(tiny)
    ckpt["model"] = {k: v for k, v in ckpt["model"].items() if not re.search(alias, k)}
    assert len(ckpt["model"]) == len(tiny.state_dict()) - 8
    torch.save(ckpt, tmp_path / "no_alias.pth")
    loaded = load_checkpoint(tmp_path / "no_alias.pth")
    assert loaded.missing_keys == () and loaded.unexpected_keys == ()
    assert_same_outputs(tiny, loaded.model)


def test_croco_act_postprocess_aliases_are_merged(tiny: GeometryTransformer, tmp_path: Path) -> None:
    ckpt = official_dict(tiny)
    ckpt["model"] = {
        re.sub(r"\.dpt\.act_postprocess\.(\d)\.", lambda m: f".dpt.act_{int(m[1]) + 1}_postprocess.", k): v
        for k, v in ckpt["model"].items()
    }
    torch.save(ckpt, tmp_path / "croco.pth")
    loaded = load_checkpoint(tmp_path / "croco.pth")
    assert loaded.missing_keys == () and loaded.unexpected_keys == ()
    assert_same_outputs(tiny, loaded.model)


def test_missing_dec_blocks2_is_copied_from_dec_blocks(tiny: GeometryTransformer, tmp_path: Path) -> None:
    ckpt = official_dict(tiny)
    ckpt["model"] = {k: v for k, v in ckpt["model"].items() if not k.startswith("dec_blocks2.")}
    torch.save(ckpt, tmp_path / "croco_init.pth")
    loaded = load_checkpoint(tmp_path / "croco_init.pth")
    assert loaded.missing_keys == ()
    reference = build("tiny")
    reference.load_state_dict(tiny.state_dict())
    reference.dec_blocks2.load_state_dict(tiny.dec_blocks.state_dict())
    assert_same_outputs(reference, loaded.model)
    blocks, blocks2 = loaded.model.dec_blocks, loaded.model.dec_blocks2
    for a, b in zip(blocks.parameters(), blocks2.parameters(), strict=True):
        assert torch.equal(a, b) and a.data_ptr() != b.data_ptr()  # copies, not shared


def test_plain_state_dict_infers_the_preset(tiny: GeometryTransformer, tmp_path: Path) -> None:
    torch.save(tiny.state_dict(), tmp_path / "plain.pth")
    loaded = load_checkpoint(tmp_path / "plain.pth")
    assert loaded.config_source == "state-dict shapes"
    assert loaded.config == preset_config("tiny")
    assert_same_outputs(tiny, loaded.model)


def test_plain_state_dict_of_a_dust3r_model(tmp_path: Path) -> None:
    torch.manual_seed(1)
    # Widths that are multiples of 64, so heads follow from the official head dim 64.
    model = build(
        "tiny",
        arch="AsymmetricCroCo3DStereo",
        head_type="dpt",
        output_mode="pts3d",
        enc_embed_dim=128,
        dec_embed_dim=64,
        dec_num_heads=1,
    ).eval()
    torch.save({"module." + k: v for k, v in model.state_dict().items()}, tmp_path / "ddp.pth")
    loaded = load_checkpoint(tmp_path / "ddp.pth")
    assert loaded.config.arch == "AsymmetricCroCo3DStereo" and loaded.config.head_type == "dpt"
    assert (loaded.config.enc_num_heads, loaded.config.dec_num_heads) == (2, 1)
    assert_same_outputs(model, loaded.model)


def test_safetensors_round_trip(tiny: GeometryTransformer, tmp_path: Path) -> None:
    pytest.importorskip("safetensors")
    path = save_checkpoint(tiny, tmp_path / "model.safetensors")
    loaded = load_checkpoint(path)
    assert loaded.config_source == "safetensors metadata" and loaded.config == tiny.config
    assert loaded.missing_keys == () and loaded.unexpected_keys == ()
    assert_same_outputs(tiny, loaded.model)


def test_safetensors_without_metadata(tiny: GeometryTransformer, tmp_path: Path) -> None:
    st = pytest.importorskip("safetensors.torch")
    tensors = {
        k: v.contiguous()
        for k, v in tiny.state_dict().items()
        if not re.search(r"\.layer\d_rn\.", k)  # like an HF export that kept one alias
    }
    st.save_file(tensors, str(tmp_path / "export.bin"))  # no suffix: sniffed from the bytes
    loaded = load_checkpoint(tmp_path / "export.bin")
    assert loaded.config_source == "state-dict shapes"
    assert_same_outputs(tiny, loaded.model)


def test_missing_and_unexpected_keys_are_reported(
    tiny: GeometryTransformer, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ckpt = official_dict(tiny)
    del ckpt["model"]["enc_norm.bias"]
    ckpt["model"]["extra_head.weight"] = torch.zeros(3)
    path = tmp_path / "partial.pth"
    torch.save(ckpt, path)
    with caplog.at_level(logging.WARNING, logger="surgical3d.model.checkpoint"):
        loaded = load_checkpoint(path)
    assert loaded.missing_keys == ("enc_norm.bias",)
    assert loaded.unexpected_keys == ("extra_head.weight",)
    assert "1 missing keys" in caplog.text and "1 unexpected keys" in caplog.text
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, strict=True)
    assert str(info.value) == (f"{path}: missing keys ['enc_norm.bias'], unexpected keys ['extra_head.weight']")


def test_missing_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.pth"
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert str(info.value) == f"{path}: no such checkpoint file"


def test_untrusted_pickle_needs_weights_only_false(tiny: GeometryTransformer, tmp_path: Path) -> None:
    ckpt = official_dict(tiny) | {"scaler": NotAllowListed()}
    path = tmp_path / "pickled.pth"
    torch.save(ckpt, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert str(info.value) == (
        f"{path}: holds objects outside the weights-only allow-list (GLOBAL "
        f"{NotAllowListed.__module__}.NotAllowListed); if you trust this file, load it with weights_only=False"
    )
    assert_same_outputs(tiny, load_checkpoint(path, weights_only=False).model)


def test_shape_mismatch_names_the_key_and_both_values(tiny: GeometryTransformer, tmp_path: Path) -> None:
    ckpt = official_dict(tiny)
    ckpt["args"].model = TINY_STRING.replace("dec_embed_dim=48", "dec_embed_dim=96")
    path = tmp_path / "mismatch.pth"
    torch.save(ckpt, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert str(info.value) == (
        f"{path}: args.model.dec_embed_dim = 96 does not match the weights: decoder_embed.weight [48, 64] gives 48"
    )


def test_no_state_dict(tmp_path: Path) -> None:
    path = tmp_path / "other.pth"
    torch.save({"epoch": 1, "note": "x"}, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert str(info.value) == f"{path}: holds no state dict (found ['epoch', 'note'])"


def test_given_config_wins(tmp_path: Path) -> None:
    torch.manual_seed(2)
    model = build("tiny").eval()
    torch.save(model.state_dict(), tmp_path / "w.pth")
    loaded = load_checkpoint(tmp_path / "w.pth", config=model.config)
    assert loaded.config_source == "given"
    assert all(p.device.type == "cpu" for p in loaded.model.parameters())
    assert_same_outputs(model, loaded.model)


def test_loading_sizes_the_model_up_without_torch_dynamo(tiny: GeometryTransformer, tmp_path: Path) -> None:
    # The meta-device model that load_checkpoint compares shapes against used to run normal_
    # on the meta device, whose Python reference imports torch._dynamo: seconds per process.
    path = save_checkpoint(tiny, tmp_path / "ckpt.pth")
    code = (
        "import sys; from surgical3d.model import load_checkpoint; "
        f"load_checkpoint({str(path)!r}); print('torch._dynamo' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == "False"
