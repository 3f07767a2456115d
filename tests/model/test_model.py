"""Geometry transformer: official key/shape layout, RoPE maths, forward pass and configs."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from model_reference import LISTINGS, official_args_model, parse_listing

from surgical3d.errors import Surgical3DError
from surgical3d.model import (
    GeometryTransformer,
    ModelConfigError,
    RoPE2D,
    build,
    format_model_string,
    grid_positions,
    parse_model_string,
    preset_config,
    preset_names,
)
from surgical3d.model.layers import Attention

# The README training strings of docs/GEOMETRY_TRANSFORMER.md §1.2, verbatim (vendored).
DUST3R_STRING = official_args_model(LISTINGS["dust3r-vitl-512-dpt"])
MAST3R_STRING = official_args_model(LISTINGS["mast3r-vitl-512"])


@pytest.fixture(scope="module")
def tiny() -> GeometryTransformer:
    torch.manual_seed(0)
    return build("tiny").eval()


def views(batch: int = 2, height: int = 48, width: int = 64, seed: int = 0) -> tuple[dict, dict]:
    gen = torch.Generator().manual_seed(seed)
    shape = torch.tensor([[height, width]] * batch)
    v1 = {"img": torch.rand(batch, 3, height, width, generator=gen) * 2 - 1, "true_shape": shape}
    v2 = {"img": torch.rand(batch, 3, height, width, generator=gen) * 2 - 1, "true_shape": shape}
    return v1, v2


# --------------------------------------------------------------------------------------------
# State-dict layout


@pytest.mark.parametrize("preset", sorted(LISTINGS))
def test_state_dict_matches_official_listing(preset: str) -> None:
    expected, header = parse_listing(LISTINGS[preset])
    assert len(expected) == header["n_keys"]
    with torch.device("meta"):
        model = build(preset)
    state = model.state_dict()
    assert set(state) == set(expected), (
        f"missing {sorted(set(expected) - set(state))[:5]}, extra {sorted(set(state) - set(expected))[:5]}"
    )
    for key, shape in expected.items():
        assert tuple(state[key].shape) == shape, key
    assert sum(p.numel() for p in model.parameters()) == header["n_params"]


@pytest.mark.parametrize("preset", sorted(LISTINGS))
def test_state_dict_key_order_follows_official_modules(preset: str) -> None:
    with torch.device("meta"):
        keys = list(build(preset).state_dict())
    tops = list(dict.fromkeys(k.split(".")[0] for k in keys))
    assert tops == [
        "mask_token",
        "patch_embed",
        "enc_blocks",
        "enc_norm",
        "decoder_embed",
        "dec_blocks",
        "dec_norm",
        "dec_blocks2",
        "downstream_head1",
        "downstream_head2",
    ]
    block = [k[len("dec_blocks.0.") :] for k in keys if k.startswith("dec_blocks.0.")]
    assert [b.rsplit(".", 2)[0] if b.count(".") > 1 else b.split(".")[0] for b in block][:3] == [
        "norm1",
        "norm1",
        "attn",
    ]
    assert block[-2:] == ["norm_y.weight", "norm_y.bias"]


def test_dpt_alias_names_share_one_module(tiny: GeometryTransformer) -> None:
    scratch = tiny.downstream_head1.dpt.scratch
    assert scratch.layer_rn[0] is scratch.layer1_rn and scratch.layer_rn[3] is scratch.layer4_rn
    state = tiny.state_dict()
    assert (
        state["downstream_head1.dpt.scratch.layer_rn.2.weight"].data_ptr()
        == state["downstream_head1.dpt.scratch.layer3_rn.weight"].data_ptr()
    )


def test_tiny_has_the_mast3r_layout() -> None:
    with torch.device("meta"):
        tiny_keys = build("tiny").state_dict()
        big_keys = build("mast3r-vitl-512").state_dict()

    def pattern(key: str) -> str:
        return re.sub(r"^(enc_blocks|dec_blocks2?)\.\d+\.", r"\1.N.", key)

    assert {pattern(k) for k in tiny_keys} == {pattern(k) for k in big_keys}


def test_hooks_match_the_official_dpt_hooks() -> None:
    assert preset_config("mast3r-vitl-512").hooks == (0, 6, 9, 12)
    assert preset_config("tiny").hooks == (0, 2, 3, 4)


# --------------------------------------------------------------------------------------------
# RoPE 2D


def rope_by_hand(tokens: np.ndarray, positions: np.ndarray, base: float) -> np.ndarray:
    """Explicit loops: first half by row y, second by column x, pairs (d, d + D/2)."""
    batch, heads, count, head_dim = tokens.shape
    half = head_dim // 2
    out = tokens.copy()
    for b in range(batch):
        for h in range(heads):
            for n in range(count):
                for axis in range(2):  # 0: y (row) on the first half, 1: x (col) on the second
                    pos = positions[b, n, axis]
                    for k in range(half // 2):
                        theta = pos * base ** (-2 * k / half)
                        u_i, v_i = axis * half + k, axis * half + k + half // 2
                        u, v = tokens[b, h, n, u_i], tokens[b, h, n, v_i]
                        out[b, h, n, u_i] = u * math.cos(theta) - v * math.sin(theta)
                        out[b, h, n, v_i] = v * math.cos(theta) + u * math.sin(theta)
    return out


@pytest.mark.parametrize(("rows", "cols", "head_dim"), [(2, 3, 8), (3, 4, 16)])
def test_rope_matches_hand_rotation(rows: int, cols: int, head_dim: int) -> None:
    rng = np.random.default_rng(1)
    tokens = rng.standard_normal((2, 2, rows * cols, head_dim))
    positions = grid_positions(2, rows, cols, "cpu")
    got = RoPE2D(100.0)(torch.from_numpy(tokens), positions).numpy()
    np.testing.assert_allclose(got, rope_by_hand(tokens, positions.numpy(), 100.0), atol=1e-12)


def test_rope_float32_and_positions_layout() -> None:
    positions = grid_positions(1, 2, 3, "cpu")
    assert positions[0].tolist() == [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]
    rng = np.random.default_rng(2)
    tokens = rng.standard_normal((1, 1, 6, 8)).astype(np.float32)
    got = RoPE2D(100.0)(torch.from_numpy(tokens), positions)
    assert got.dtype == torch.float32
    expected = rope_by_hand(tokens.astype(np.float64), positions.numpy(), 100.0)
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-5)


def rope_formula(tokens: np.ndarray, positions: np.ndarray, base: float = 100.0) -> np.ndarray:
    """§1.4 in float64 numpy: half 0 turns by y, half 1 by x; pair (k, k + D/2) by pos * base^(-2k/D)."""
    head_dim = tokens.shape[-1]
    half = head_dim // 2
    k = np.arange(half // 2, dtype=np.float64)
    out = np.empty_like(tokens, dtype=np.float64)
    for axis in range(2):
        theta = positions[:, None, :, axis, None].astype(np.float64) * base ** (-2.0 * k / half)  # (B,1,N,D/2)
        u = tokens[..., axis * half : axis * half + half // 2]
        v = tokens[..., axis * half + half // 2 : (axis + 1) * half]
        out[..., axis * half : axis * half + half // 2] = u * np.cos(theta) - v * np.sin(theta)
        out[..., axis * half + half // 2 : (axis + 1) * half] = v * np.cos(theta) + u * np.sin(theta)
    return out


def random_positions(rng: np.random.Generator, batch: int, count: int, high: int = 64) -> np.ndarray:
    return rng.integers(0, high, size=(batch, count, 2))


@pytest.mark.parametrize("head_dim", [4, 8, 16, 64])
def test_rope_equals_the_formula_on_random_positions(head_dim: int) -> None:
    rng = np.random.default_rng(head_dim)
    tokens = rng.standard_normal((3, 2, 17, head_dim))
    positions = random_positions(rng, 3, 17)  # not a grid: any (y, x), repeats included
    got = RoPE2D(100.0)(torch.from_numpy(tokens), torch.from_numpy(positions)).numpy()
    np.testing.assert_allclose(got, rope_formula(tokens, positions), rtol=0, atol=1e-12)
    # Not the identity: a token away from the origin is turned.
    assert np.abs(got - tokens).max() > 0.1


def test_rope_keeps_norms() -> None:
    rng = np.random.default_rng(7)
    tokens = torch.from_numpy(rng.standard_normal((2, 3, 40, 64)))
    positions = torch.from_numpy(random_positions(rng, 2, 40, high=500))
    rotated = RoPE2D(100.0)(tokens, positions)
    torch.testing.assert_close(rotated.norm(dim=-1), tokens.norm(dim=-1), rtol=0, atol=1e-12)


def test_rope_dot_product_depends_only_on_the_position_difference() -> None:
    rng = np.random.default_rng(8)
    rope = RoPE2D(100.0)
    q = torch.from_numpy(rng.standard_normal((1, 1, 30, 32)))
    k = torch.from_numpy(rng.standard_normal((1, 1, 30, 32)))
    pos_q = torch.from_numpy(random_positions(rng, 1, 30))
    pos_k = torch.from_numpy(random_positions(rng, 1, 30))

    def dots(shift: tuple[int, int], pq: torch.Tensor = pos_q) -> torch.Tensor:
        offset = torch.tensor(shift)
        return (rope(q, pq + offset) * rope(k, pos_k + offset)).sum(-1)

    reference = dots((0, 0))
    for shift in ((1, 0), (0, 5), (37, 11), (200, 300)):
        torch.testing.assert_close(dots(shift), reference, rtol=0, atol=1e-11)
    # ... and it does depend on the difference: move q alone and the products change.
    moved = dots((0, 0), pos_q + torch.tensor([0, 3]))
    assert (moved - reference).abs().max() > 0.1


def test_attention_qkv_layout_is_q_k_v_head_major() -> None:
    torch.manual_seed(3)
    dim, heads = 16, 2
    attn = Attention(dim, heads, RoPE2D(100.0)).double()
    x = torch.randn(1, 6, dim, dtype=torch.float64)
    pos = grid_positions(1, 2, 3, "cpu")
    w, b = attn.qkv.weight, attn.qkv.bias
    hd = dim // heads
    outs = []
    for h in range(heads):
        rows = [slice(part * dim + h * hd, part * dim + (h + 1) * hd) for part in range(3)]
        q, k, v = (x @ w[r].T + b[r] for r in rows)
        q = attn.rope(q[:, None], pos)[:, 0]
        k = attn.rope(k[:, None], pos)[:, 0]
        weights = torch.softmax(q @ k.transpose(-1, -2) * hd**-0.5, dim=-1)
        outs.append(weights @ v)
    expected = attn.proj(torch.cat(outs, dim=-1))
    torch.testing.assert_close(attn(x, pos), expected)


# --------------------------------------------------------------------------------------------
# Forward pass


def test_forward_shapes_and_ranges(tiny: GeometryTransformer) -> None:
    v1, v2 = views()
    with torch.inference_mode():
        res1, res2 = tiny(v1, v2)
    assert set(res1) == {"pts3d", "conf", "desc", "desc_conf"}
    assert set(res2) == {"pts3d_in_other_view", "conf", "desc", "desc_conf"}
    for res, pts in ((res1, "pts3d"), (res2, "pts3d_in_other_view")):
        assert res[pts].shape == (2, 48, 64, 3)
        assert res["conf"].shape == res["desc_conf"].shape == (2, 48, 64)
        assert res["desc"].shape == (2, 48, 64, 24)
        assert bool((res["conf"] > 1).all()) and bool((res["desc_conf"] > 0).all())
        norms = res["desc"].norm(dim=-1)
        torch.testing.assert_close(norms, torch.ones_like(norms))


def test_dust3r_head_outputs_no_descriptors() -> None:
    torch.manual_seed(0)
    model = build("tiny", arch="AsymmetricCroCo3DStereo", head_type="dpt", output_mode="pts3d")
    with torch.inference_mode():
        res1, res2 = model(*views(batch=1))
    assert set(res1) == {"pts3d", "conf"} and set(res2) == {"pts3d_in_other_view", "conf"}


def test_post_processing_formulas(tiny: GeometryTransformer) -> None:
    v1, v2 = views(batch=1)
    with torch.inference_mode():
        tokens = tiny.pair_tokens(v1, v2)
        raw = tiny.downstream_head1.dpt(tokens.tokens1, (48, 64)).permute(0, 2, 3, 1)
        res1, _ = tiny(v1, v2)
    xyz, c = raw[..., :3].double(), raw[..., 3].double()
    d = xyz.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(res1["pts3d"].double(), xyz / d * torch.expm1(d), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(res1["conf"].double(), 1 + c.exp(), atol=1e-5, rtol=1e-5)


def test_decoders_read_each_others_previous_layer(tiny: GeometryTransformer) -> None:
    # At init dec_blocks2 is a copy of dec_blocks: swapping the views must then swap the token
    # lists exactly, which holds only if both branches read the other's *previous* layer.
    v1, v2 = views(batch=1)
    with torch.inference_mode():
        a = tiny.pair_tokens(v1, v2)
        b = tiny.pair_tokens(v2, v1)
    for t1, t2 in zip(a.tokens1, b.tokens2, strict=True):
        torch.testing.assert_close(t1, t2)
    assert len(a.tokens1) == 1 + tiny.config.dec_depth


def test_multilevel_tokens(tiny: GeometryTransformer) -> None:
    v1, v2 = views()
    with torch.inference_mode():
        levels1, levels2 = tiny.multilevel_tokens(v1, v2)
        tokens = tiny.pair_tokens(v1, v2)
        enc, _, _ = tiny.encode(v1["img"], v1["true_shape"])
    assert len(levels1) == len(levels2) == 4
    assert [tuple(t.shape) for t in levels1] == [(2, 12, 64), (2, 12, 48), (2, 12, 48), (2, 12, 48)]
    torch.testing.assert_close(levels1[0], enc)
    for level, hook in zip(levels2, (0, 2, 3, 4), strict=True):
        torch.testing.assert_close(level, tokens.tokens2[hook])
    # The last level is the dec_norm-ed output the heads read: zero mean per token.
    torch.testing.assert_close(levels1[3].mean(-1), torch.zeros(2, 12), atol=0.2, rtol=0)


def test_portrait_samples_are_transposed_like_the_official_code(tiny: GeometryTransformer) -> None:
    gen = torch.Generator().manual_seed(5)
    portrait = torch.rand(1, 3, 64, 48, generator=gen) * 2 - 1  # true orientation H=64, W=48
    landscape = torch.rand(1, 3, 48, 64, generator=gen) * 2 - 1
    other = torch.rand(2, 3, 48, 64, generator=gen) * 2 - 1
    with torch.inference_mode():
        # Reference: each sample alone at its true orientation (the official inference path).
        ref_p, _ = tiny({"img": portrait}, {"img": other[1:].transpose(-1, -2)})
        ref_l, _ = tiny({"img": landscape}, {"img": other[:1]})
        # Training storage: a landscape batch, the portrait sample stored transposed.
        shape = torch.tensor([[48, 64], [64, 48]])
        mixed, _ = tiny(
            {"img": torch.cat((landscape, portrait.transpose(-1, -2))), "true_shape": shape},
            {"img": other, "true_shape": shape},
        )
    assert mixed["pts3d"].shape == (2, 48, 64, 3)
    for key in ("pts3d", "conf", "desc", "desc_conf"):
        torch.testing.assert_close(mixed[key][0], ref_l[key][0], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(mixed[key][1], ref_p[key][0].transpose(0, 1), atol=1e-4, rtol=1e-4)


def test_views_of_different_sizes(tiny: GeometryTransformer) -> None:
    with torch.inference_mode():
        res1, res2 = tiny({"img": torch.zeros(1, 3, 48, 64)}, {"img": torch.zeros(1, 3, 32, 32)})
    assert res1["pts3d"].shape == (1, 48, 64, 3)
    assert res2["pts3d_in_other_view"].shape == (1, 32, 32, 3)


def test_odd_token_grid_crops_like_dpt(tiny: GeometryTransformer) -> None:
    # 3 x 5 tokens: the stride-2 level has 2 x 3 cells, 4 x 6 after fusion, cropped to 3 x 5.
    with torch.inference_mode():
        res1, _ = tiny(*views(batch=1, height=48, width=80))
    assert res1["pts3d"].shape == (1, 48, 80, 3)


def test_bad_inputs_raise_with_shapes(tiny: GeometryTransformer) -> None:
    with pytest.raises(ValueError, match=r"not a multiple of the patch 16"):
        tiny({"img": torch.zeros(1, 3, 40, 64)}, {"img": torch.zeros(1, 3, 40, 64)})
    with pytest.raises(ValueError, match=r"true_shape \[40, 40\] matches neither"):
        bad = {"img": torch.zeros(1, 3, 48, 64), "true_shape": torch.tensor([[40, 40]])}
        tiny(bad, bad)


def test_backward_reaches_every_parameter() -> None:
    torch.manual_seed(0)
    model = build("tiny")
    res1, res2 = model(*views(batch=1))
    loss = sum(r[k].float().mean() for r in (res1, res2) for k in r)
    loss.backward()
    unused = {n for n, p in model.named_parameters() if p.grad is None}
    # Unused in the official model too: mask_token (CroCo pretraining) and refinenet4's
    # resConfUnit1 (the coarsest fusion block has no skip input), both kept for the key set.
    expected = {"mask_token"} | {
        f"downstream_head{h}.dpt.scratch.refinenet4.resConfUnit1.conv{c}.{w}"
        for h in (1, 2)
        for c in (1, 2)
        for w in ("weight", "bias")
    }
    assert unused == expected


def test_freeze_encoder() -> None:
    model = build("tiny", freeze="encoder")
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}
    assert "mask_token" in frozen and "patch_embed.proj.weight" in frozen
    assert "enc_blocks.0.attn.qkv.weight" in frozen and "enc_norm.weight" not in frozen


def test_sdpa_matches_explicit_softmax() -> None:
    torch.manual_seed(4)
    q, k, v = (torch.randn(2, 3, 5, 8, dtype=torch.float64) for _ in range(3))
    explicit = torch.softmax(q @ k.transpose(-1, -2) * 8**-0.5, dim=-1) @ v
    torch.testing.assert_close(F.scaled_dot_product_attention(q, k, v), explicit)


# --------------------------------------------------------------------------------------------
# Configs, presets and the official constructor string


def test_official_strings_build_the_presets_without_eval() -> None:
    assert parse_model_string(DUST3R_STRING) == preset_config("dust3r-vitl-512-dpt")
    mast3r = parse_model_string(MAST3R_STRING)
    assert mast3r == preset_config("mast3r-vitl-512")
    assert mast3r.depth_mode == ("exp", -math.inf, math.inf)
    assert mast3r.conf_mode == ("exp", 1, math.inf) and mast3r.desc_conf_mode == (
        "exp",
        0,
        math.inf,
    )
    assert mast3r.local_feat_dim == 24 and mast3r.two_confs and mast3r.rope_base == 100.0


def test_written_string_is_the_readme_string() -> None:
    for preset, text in (
        ("dust3r-vitl-512-dpt", DUST3R_STRING),
        ("mast3r-vitl-512", MAST3R_STRING),
    ):
        assert format_model_string(preset_config(preset)).replace(" ", "") == text.replace(" ", "")


@pytest.mark.parametrize("name", preset_names())
def test_string_round_trip(name: str) -> None:
    cfg = preset_config(name)
    assert parse_model_string(format_model_string(cfg)) == cfg


def test_parser_accepts_common_spellings_of_inf() -> None:
    text = MAST3R_STRING.replace("-inf", "-float('inf')").replace("0,inf", "0,np.inf")
    assert parse_model_string(text) == preset_config("mast3r-vitl-512")


def test_parser_fills_official_defaults() -> None:
    cfg = parse_model_string("AsymmetricCroCo3DStereo(pos_embed='RoPE100', head_type='dpt')")
    assert (cfg.enc_embed_dim, cfg.enc_depth, cfg.dec_embed_dim, cfg.dec_depth) == (768, 12, 512, 8)
    assert cfg.img_size == (224, 224) and cfg.patch_embed_cls == "PatchEmbedDust3R"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "__import__('os').system('echo pwned')",
            "args.model = \"__import__('os').system('echo pwned')\": must be a call like AsymmetricMASt3R(...)",
        ),
        (
            "AsymmetricMASt3R(enc_depth=__import__('os').getpid())",
            "args.model.enc_depth = \"__import__('os').getpid()\": not a literal: __import__('os').getpid()",
        ),
        (
            "Net(enc_depth=2)",
            "args.model = 'Net': unknown model class; known: AsymmetricCroCo3DStereo, AsymmetricMASt3R",
        ),
        (
            "AsymmetricCroCo3DStereo(head_type='dpt')",
            "pos_embed = 'cosine': only 'RoPE<base>' is supported",
        ),
        (
            "AsymmetricCroCo3DStereo(pos_embed='RoPE100')",
            "head_type = 'linear': supported: 'dpt', 'catmlp+dpt'",
        ),
    ],
)
def test_parser_errors(text: str, message: str) -> None:
    with pytest.raises(ModelConfigError) as info:
        parse_model_string(text)
    assert str(info.value) == message


def test_parser_rejects_unknown_keywords() -> None:
    with pytest.raises(ModelConfigError, match=r"^args\.model\.foo = '1': unknown keyword of "):
        parse_model_string("AsymmetricMASt3R(foo=1)")


def test_unknown_preset_lists_known_names() -> None:
    with pytest.raises(ModelConfigError) as info:
        build("vitl")
    assert str(info.value) == (
        "model.preset = 'vitl': unknown model preset; known: dust3r-vitl-512-dpt, mast3r-vitl-512, tiny, tiny-wide"
    )
    assert isinstance(info.value, Surgical3DError)


def test_unknown_override_lists_fields() -> None:
    with pytest.raises(ModelConfigError, match=r"^depth = 3: unknown model config field; known: arch, "):
        build("tiny", depth=3)


def test_invalid_override_names_rule() -> None:
    with pytest.raises(ModelConfigError) as info:
        build("tiny", enc_num_heads=3)
    assert str(info.value) == "enc_num_heads = 3: must divide enc_embed_dim 64"
    with pytest.raises(ModelConfigError) as info:
        build("tiny", enc_num_heads=32)
    assert str(info.value) == "enc_num_heads = 32: enc_embed_dim 64 / heads must be a multiple of 4"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("AsymmetricMASt3R(enc_depth=1000000000)", "enc_depth = 1000000000: must be at most 64"),
        ("AsymmetricMASt3R(dec_depth=65)", "dec_depth = 65: must be at most 64"),
        ("AsymmetricMASt3R(enc_embed_dim=8192, enc_num_heads=128)", "enc_embed_dim = 8192: must be at most 4096"),
        ("AsymmetricMASt3R(patch_size=4096)", "patch_size = 4096: must be at most 64"),
        ("AsymmetricMASt3R(mlp_ratio=1e6)", "mlp_ratio = 1000000.0: must be at most 16"),
        ("AsymmetricMASt3R(mlp_ratio=float('nan'))", "mlp_ratio = nan: must be a positive number"),
        ("AsymmetricMASt3R(dpt_feature_dim=100000)", "dpt_feature_dim = 100000: must be at most 4096"),
        (
            "AsymmetricMASt3R(dpt_layer_dims=(16, 24, 32, 100000))",
            "dpt_layer_dims = (16, 24, 32, 100000): must each be at most 4096",
        ),
        (
            MAST3R_STRING.replace("desc24", "desc100000000"),
            "output_mode = 'pts3d+desc100000000': descriptor width must be 1 to 1024",
        ),
    ],
)
def test_sizes_are_capped_before_anything_is_built(text: str, message: str) -> None:
    with pytest.raises(ModelConfigError) as info:
        parse_model_string(text)
    assert str(info.value) == message


def test_attribute_of_a_call_is_not_a_literal() -> None:
    # ``np.inf`` is a constant; ``__import__('os').inf`` is a call, whatever its attribute.
    text = MAST3R_STRING.replace("('exp',0,inf)", "('exp',0,__import__('os').inf)")
    with pytest.raises(ModelConfigError) as info:
        parse_model_string(text)
    assert str(info.value) == (
        "args.model.desc_conf_mode = \"('exp',0,__import__('os').inf)\": not a literal: __import__('os').inf"
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("AsymmetricMASt3R(enc_depth=2.5)", "enc_depth = 2.5: must be a positive integer"),
        ("AsymmetricMASt3R(two_confs='yes')", "two_confs = 'yes': must be True or False"),
        (
            "AsymmetricMASt3R(img_size=(512, 'a'))",
            "img_size = (512, 'a'): must be an int or a pair of ints",
        ),
    ],
)
def test_parser_checks_value_types(text: str, message: str) -> None:
    with pytest.raises(ModelConfigError) as info:
        parse_model_string(text)
    assert str(info.value) == message
