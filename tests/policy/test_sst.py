"""The SST policy network (issue 17): config and presets, the connectors over the side-by-side
grid and its 2-D sine encoding, the query decoder, the frozen backbone, the masked normalised
MSE, the paper preset's size on the meta device, and a tiny overfit smoke."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from surgical3d.errors import OptionError
from surgical3d.policy.config import (
    CONNECTOR_NAMES,
    NOT_IN_PAPER,
    PolicyConfig,
    PolicyConfigError,
    policy_preset,
    policy_preset_names,
)
from surgical3d.policy.connector import connectors, sine_position_embedding_2d
from surgical3d.policy.decoder import QueryDecoder
from surgical3d.policy.sst import SSTPolicy
from surgical3d.recipe.loading import field_docs, load_config

A, S, K = 7, 8, 20  # action width, state width, tiny chunk
H, W = 96, 128  # tiny per-eye image (8 x 6 tokens of 16 px)


def _stats(action_dim: int = A, state_dim: int = S, mean: float = 0.0, std: float = 1.0) -> dict:
    return {
        "action": {"mean": np.full(action_dim, mean), "std": np.full(action_dim, std)},
        "observation.state": {"mean": np.full(state_dim, mean), "std": np.full(state_dim, std)},
    }


def _batch(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.left": torch.rand(n, 3, H, W, generator=g),
        "observation.images.right": torch.rand(n, 3, H, W, generator=g),
        "observation.state": torch.randn(n, S, generator=g),
        "action": torch.randn(n, K, A, generator=g),
        "action_is_pad": torch.zeros(n, K, dtype=torch.bool),
    }


def _policy(seed: int = 0, **overrides) -> SSTPolicy:
    torch.manual_seed(seed)
    return SSTPolicy(policy_preset("tiny", **overrides), A, S, _stats())


@pytest.fixture(scope="module")
def tiny() -> tuple[SSTPolicy, dict[str, torch.Tensor], tuple[list[torch.Tensor], list[torch.Tensor]]]:
    policy = _policy()
    batch = _batch(2)
    tokens = policy.backbone_tokens(batch["observation.images.left"], batch["observation.images.right"])
    return policy, batch, tokens


# --------------------------------------------------------------------------------------------
# Config


def test_presets_hold_the_documented_values():
    tiny = policy_preset("tiny")
    assert (tiny.geometry_preset, tiny.image_size, tiny.token_grid) == ("tiny", (96, 128), (6, 8))
    assert (tiny.connector, tiny.level_dim, tiny.connector_hidden, tiny.d_model) == ("msfc", 32, 64, 64)
    assert (tiny.n_layers, tiny.n_heads, tiny.dim_feedforward, tiny.chunk_size) == (2, 4, 128, 20)
    paper = policy_preset("sst-paper")
    assert (paper.geometry_preset, paper.image_size, paper.token_grid) == ("mast3r-vitl-512", (288, 512), (18, 32))
    assert (paper.level_dim, paper.connector_hidden, paper.d_model, paper.n_layers) == (256, 768, 768, 12)
    assert (paper.n_heads, paper.dim_feedforward, paper.dropout, paper.chunk_size) == (12, 3072, 0.1, 100)
    assert (paper.ensemble_coeff, paper.ensemble_order, paper.freeze_geometry) == (0.1, "oldest_first", True)
    assert paper.not_in_paper == NOT_IN_PAPER and set(NOT_IN_PAPER) <= {f.name for f in dataclasses.fields(paper)}
    assert policy_preset_names() == ("sst-paper", "tiny")
    assert connectors.names() == CONNECTOR_NAMES


def test_every_field_is_documented_and_the_option_loader_builds_it(tmp_path: Path):
    docs = field_docs(PolicyConfig)
    assert set(docs) == {f.name for f in dataclasses.fields(PolicyConfig)} and all(docs.values())
    path = tmp_path / "policy.toml"
    path.write_text('connector = "lfc"\nimage_size = [48, 64]\nstate_as_token = false\n')
    cfg = load_config(PolicyConfig, path, overrides=["n_layers=3"])
    assert (cfg.connector, cfg.image_size, cfg.state_as_token, cfg.n_layers) == ("lfc", (48, 64), False, 3)
    path.write_text('connector = "fpn"\n')
    with pytest.raises(OptionError) as err:
        load_config(PolicyConfig, path)
    assert str(err.value) == f"{path}: connector = 'fpn': unknown connector; known: lfc, msc, msfc"
    path.write_text("n_head = 4\n")
    with pytest.raises(OptionError, match=r"n_head = 4: unknown key \(known: \['chunk_size'"):
        load_config(PolicyConfig, path)


BAD_CONFIGS = [
    ({"connector": "fpn"}, "connector = 'fpn': unknown connector; known: lfc, msc, msfc"),
    (
        {"image_size": (100, 128)},
        "image_size = (100, 128): height and width must be positive multiples of the patch size 16",
    ),
    (
        {"image_size": (0, 128)},
        "image_size = (0, 128): height and width must be positive multiples of the patch size 16",
    ),
    ({"image_size": (96,)}, "image_size = (96,): expected (height, width) as two integers"),
    ({"n_heads": 5}, "n_heads = 5: must divide d_model = 64"),
    (
        {"d_model": 66, "n_heads": 2},
        "d_model = 66: must be a multiple of 4 (the 2-D sine encoding pairs sin/cos for y and x)",
    ),
    ({"n_layers": 0}, "n_layers = 0: must be an integer >= 1"),
    ({"chunk_size": 2.5}, "chunk_size = 2.5: must be an integer >= 1"),
    ({"dropout": 1.0}, "dropout = 1.0: must be in [0, 1)"),
    ({"ensemble_coeff": math.inf}, "ensemble_coeff = inf: must be a finite number"),
    ({"ensemble_order": "newest"}, "ensemble_order = 'newest': unknown order; known: oldest_first, newest_first"),
    (
        {"geometry_preset": "vit-h"},
        "geometry_preset = 'vit-h': unknown geometry preset; known: dust3r-vitl-512-dpt, mast3r-vitl-512, tiny, tiny-wide",
    ),
    ({"not_in_paper": ("d_modle",)}, "not_in_paper = ('d_modle',): names no policy field: d_modle"),
    (
        {"heads": 4},
        "heads = 4: unknown policy field (known: ['chunk_size', 'connector', 'connector_hidden', 'd_model',",
    ),
]


@pytest.mark.parametrize(("overrides", "message"), BAD_CONFIGS)
def test_bad_config_values_give_one_line_errors(overrides, message):
    with pytest.raises(PolicyConfigError) as err:
        policy_preset("tiny", **overrides)
    assert str(err.value).startswith(message) and "\n" not in str(err.value)
    if not message.startswith("heads"):
        assert str(err.value) == message


def test_unknown_preset_and_connector_lookups_list_the_names():
    with pytest.raises(PolicyConfigError) as err:
        policy_preset("sst")
    assert str(err.value) == "policy.preset = 'sst': unknown policy preset; known: sst-paper, tiny"
    with pytest.raises(PolicyConfigError) as err:
        connectors.get("fpn")
    assert str(err.value) == "connector = 'fpn': unknown connector; known: lfc, msc, msfc"


# --------------------------------------------------------------------------------------------
# Connectors and the 2-D sine encoding


def _gelu(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * x * (1 + torch.erf(x / math.sqrt(2)))


def _side_by_side_by_loops(left: torch.Tensor, right: torch.Tensor, h: int, w: int) -> torch.Tensor:
    out = torch.zeros(left.shape[0], h * 2 * w, left.shape[-1])
    for r in range(h):
        for c in range(2 * w):
            src, col = (left, c) if c < w else (right, c - w)
            out[:, r * (2 * w) + c] = src[:, r * w + col]
    return out


def test_msfc_equals_a_hand_written_computation_on_real_tiny_tokens(tiny):
    policy, _, (left, right) = tiny
    assert [t.shape for t in left] == [(2, 48, 64), (2, 48, 48), (2, 48, 48), (2, 48, 48)]
    conn = policy.connector
    fused = []
    for view in (left, right):
        parts = [x @ lin.weight.T + lin.bias for x, lin in zip(view, conn.proj)]
        cat = torch.cat(parts, dim=-1)
        assert cat.shape == (2, 48, 128)
        hidden = _gelu(cat @ conn.mlp.fc1.weight.T + conn.mlp.fc1.bias)
        fused.append(hidden @ conn.mlp.fc2.weight.T + conn.mlp.fc2.bias)
    expected = _side_by_side_by_loops(fused[0], fused[1], 6, 8)
    with torch.no_grad():
        (memory,) = conn(left, right)
    assert memory.shape == (2, 6 * 16, 64)
    torch.testing.assert_close(memory, expected, atol=1e-5, rtol=1e-5)


def _sine_closed_form(y: int, x: int, c: int, height: int, width: int, dim: int) -> float:
    half = dim // 2
    pos = (y + 1) / (height + 1e-6) * 2 * math.pi if c < half else (x + 1) / (width + 1e-6) * 2 * math.pi
    i = c if c < half else c - half
    angle = pos / 10000 ** (2 * (i // 2) / half)
    return math.sin(angle) if i % 2 == 0 else math.cos(angle)


def test_sine_encoding_matches_the_closed_form_and_separates_the_views(tiny):
    policy = tiny[0]
    pe = policy.connector.pos_embed[0]
    assert pe.shape == (6 * 16, 64)
    torch.testing.assert_close(pe, sine_position_embedding_2d(6, 16, 64))
    for y, x in [(0, 0), (0, 15), (2, 7), (2, 8), (5, 3), (5, 15)]:
        want = torch.tensor([_sine_closed_form(y, x, c, 6, 16, 64) for c in range(64)])
        torch.testing.assert_close(pe[y * 16 + x], want, atol=1e-5, rtol=0)
    grid = pe.reshape(6, 16, 64)
    left_half, right_half = grid[:, :8], grid[:, 8:]
    assert (left_half - right_half).abs().amax(dim=-1).min() > 0.1  # every position pair differs
    torch.testing.assert_close(left_half[..., :32], right_half[..., :32])  # same rows: same y code


def test_lfc_and_msc_build_with_the_same_interface(tiny):
    _, _, (left, right) = tiny
    dims = (64, 48, 48, 48)
    lfc = connectors.build(policy_preset("tiny", connector="lfc"), dims, (6, 8))
    msc = connectors.build(policy_preset("tiny", connector="msc"), dims, (6, 8))
    with torch.no_grad():
        (one,) = lfc(left, right)
        four = msc(left, right)
    assert one.shape == (2, 96, 64) and (lfc.n_memories, msc.n_memories) == (1, 4)
    assert [m.shape for m in four] == [(2, 96, 64)] * 4
    # lfc reads only the last level: the others can be anything.
    noisy = [torch.randn_like(t) for t in left[:3]] + [left[3]]
    with torch.no_grad():
        torch.testing.assert_close(lfc(noisy, [*right[:3], right[3]])[0], one)
        for level in range(4):
            lin = msc.proj[level]
            want = _side_by_side_by_loops(
                left[level] @ lin.weight.T + lin.bias, right[level] @ lin.weight.T + lin.bias, 6, 8
            )
            torch.testing.assert_close(four[level], want, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match=r"left view: token levels of widths \(64, 48, 48\), expected"):
        lfc(left[:3], right)


def test_msc_assigns_decoder_layer_j_to_level_floor_4j_over_l():
    dec = QueryDecoder(policy_preset("tiny", n_layers=12, d_model=16, n_heads=2), A, S)
    assert [dec.memory_for_layer(j, 4) for j in range(12)] == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert [dec.memory_for_layer(j, 1) for j in range(12)] == [0] * 12
    # Two layers over four memories: layer 0 reads level 0, layer 1 reads level 2; 1 and 3 are unread.
    two = QueryDecoder(policy_preset("tiny", connector="msc"), A, S).eval()
    memories, pos, state = [torch.randn(2, 96, 64) for _ in range(4)], torch.randn(1, 96, 64), torch.randn(2, S)
    with torch.no_grad():
        out = two(memories, pos, state)
        for level, read in ((0, True), (1, False), (2, True), (3, False)):
            changed = [m + (i == level) for i, m in enumerate(memories)]
            assert torch.equal(two(changed, pos, state), out) is not read


# --------------------------------------------------------------------------------------------
# Decoder and the policy


def test_decoder_shapes_and_the_state_token():
    cfg = policy_preset("tiny")
    dec = QueryDecoder(cfg, A, S).eval()
    memory, pos = torch.randn(3, 96, 64), torch.randn(1, 96, 64)
    state = torch.randn(3, S)
    out = dec([memory], pos, state)
    assert out.shape == (3, K, A)
    other = state.clone()
    other[0] += 1
    changed = dec([memory], pos, other)
    assert not torch.allclose(changed[0], out[0]) and torch.allclose(changed[1:], out[1:], atol=1e-6)
    with pytest.raises(ValueError, match=r"state must be \(3, 8\), got None"):
        dec([memory], pos, None)
    blind = QueryDecoder(policy_preset("tiny", state_as_token=False, pre_norm=True), A, 0)
    assert blind([memory], pos).shape == (3, K, A) and not hasattr(blind, "state_proj")


def test_the_side_by_side_layout_tells_the_views_apart(tiny):
    policy, batch, (left, right) = tiny
    policy.eval()
    with torch.no_grad():
        chunk = policy.predict_chunk(batch, tokens=(left, right))
        swapped = policy.predict_chunk(batch, tokens=(right, left))
    assert chunk.shape == (2, K, A)
    assert (chunk - swapped).abs().max() > 1e-3


def test_paper_preset_on_the_meta_device():
    cfg = policy_preset("sst-paper")
    with torch.device("meta"):
        policy = SSTPolicy(cfg, 14, 14, _stats(14, 14))
    assert len(policy.decoder.layers) == 12 and policy.decoder.query_embed.weight.shape == (100, 768)
    assert policy.decoder.layers[0].linear1.weight.shape == (3072, 768)
    assert policy.connector.pos_embed.shape == (1, 18 * 64, 768)
    assert [p.weight.shape[1] for p in policy.connector.proj] == [1024, 768, 768, 768]
    geometry = sum(p.numel() for p in policy.geometry.parameters())
    total, trainable = policy.num_parameters(), policy.num_parameters(trainable_only=True)
    print(f"sst-paper: {total:,} parameters, {trainable:,} trainable, geometry {geometry:,}")
    assert total == geometry + trainable
    assert geometry > 500_000_000 and trainable < 200_000_000
    ids = {id(p) for p in policy.geometry.parameters()}
    assert not any(id(p) in ids for p in policy.trainable_parameters())


def test_frozen_geometry_gets_no_gradient_and_stays_in_eval_mode():
    policy = _policy()
    batch = _batch(2, seed=1)
    policy.train()
    assert policy.training and policy.decoder.training and not policy.geometry.training
    assert not any(m.training for m in policy.geometry.modules())
    loss, metrics = policy(batch)
    loss.backward()
    assert all(p.grad is None for p in policy.geometry.parameters())
    assert all(p.grad is not None for p in policy.trainable_parameters())
    assert set(metrics) == {"mse", "l1"} and metrics["mse"].requires_grad is False
    tiny_total = policy.num_parameters()
    print(f"tiny: {tiny_total:,} parameters, {policy.num_parameters(trainable_only=True):,} trainable")
    unfrozen = _policy(freeze_geometry=False)
    unfrozen.train()
    assert unfrozen.geometry.training and unfrozen.num_parameters(trainable_only=True) > policy.num_parameters(True)


def test_loss_is_mse_in_normalised_units_over_non_padded_entries():
    torch.manual_seed(0)
    policy = SSTPolicy(policy_preset("tiny"), A, S, _stats(mean=1.0, std=2.0)).eval()
    batch = dict(_batch(3, seed=2))
    tokens = policy.backbone_tokens(batch["observation.images.left"], batch["observation.images.right"])
    pad = torch.zeros(3, K, dtype=torch.bool)
    pad[0, 15:] = True
    pad[2] = True  # an all-pad row
    batch["action_is_pad"] = pad
    with torch.no_grad():
        loss, metrics = policy(batch, tokens=tokens)
        pred = (policy.predict_chunk(batch, tokens=tokens) - 1.0) / (2.0 + 1e-8)
    target = (batch["action"] - 1.0) / (2.0 + 1e-8)
    valid = ~pad
    want = ((pred - target)[valid] ** 2).mean()
    torch.testing.assert_close(loss, want, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(metrics["l1"], (pred - target)[valid].abs().mean(), atol=1e-6, rtol=1e-5)
    # Padded targets do not matter.
    changed = dict(batch, action=batch["action"].clone())
    changed["action"][pad] = 1e6
    with torch.no_grad():
        assert policy(changed, tokens=tokens)[0] == loss
    # The all-pad row contributes nothing: the loss of the first two rows alone is the same.
    two = {k: v[:2] for k, v in batch.items()}
    with torch.no_grad():
        alone = policy(two, tokens=([t[:2] for t in tokens[0]], [t[:2] for t in tokens[1]]))[0]
    torch.testing.assert_close(alone, loss, atol=1e-6, rtol=1e-6)


def test_backbone_checks_the_image_size():
    policy = _policy()
    with pytest.raises(ValueError, match=r"left images must be \(B, 3, 96, 128\), got \(1, 3, 64, 128\)"):
        policy.backbone_tokens(torch.rand(1, 3, 64, 128), torch.rand(1, 3, 96, 128))
    with pytest.raises(ValueError, match=r"stats of 'action' have 7 dimensions, the policy 6"):
        SSTPolicy(policy_preset("tiny"), 6, S, _stats())


def test_tiny_sst_overfits_eight_samples_with_cached_tokens():
    torch.manual_seed(0)
    data = _batch(8, seed=3)
    stats = {
        "action": {"mean": data["action"].mean((0, 1)).numpy(), "std": data["action"].std((0, 1)).numpy()},
        "observation.state": {
            "mean": data["observation.state"].mean(0).numpy(),
            "std": data["observation.state"].std(0).numpy(),
        },
    }
    policy = SSTPolicy(policy_preset("tiny"), A, S, stats)
    tokens = policy.backbone_tokens(data["observation.images.left"], data["observation.images.right"])
    opt = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-3)
    policy.train()
    losses = []
    for _ in range(150):
        loss, metrics = policy(data, tokens=tokens)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(metrics["mse"]))
    policy.eval()
    with torch.no_grad():
        final = float(policy(data, tokens=tokens)[0])
    print(f"overfit: normalised MSE {losses[0]:.3f} -> {final:.4f}")
    assert final < 0.05 and final < losses[0] / 10
