"""The ACT baseline (surgical3d/policy/act.py, resnet.py): parameter counts derived by hand from
the architecture, closed forms of the position encodings and the KL term, masking, inference,
an overfit smoke run and the config rules."""

from __future__ import annotations

import math

import pytest
import torch

from surgical3d.errors import OptionError
from surgical3d.policy.act import (
    IMAGE_KEYS,
    ACTConfig,
    ACTPolicy,
    SinusoidalPositionEmbedding2d,
    act_preset,
    kl_divergence,
    masked_l1,
    sine_position_encoding_1d,
)
from surgical3d.policy.resnet import ResNet18
from surgical3d.recipe import field_docs, load_config

S, A = 10, 7  # state and action dimensions of the tests


def _stats(s: int = S, a: int = A) -> dict:
    return {
        "observation.state": {"mean": [0.5] * s, "std": [2.0] * s},
        "action": {"mean": [0.1 * i for i in range(a)], "std": [0.5 + 0.1 * i for i in range(a)]},
    }


def _policy(**overrides) -> ACTPolicy:
    torch.manual_seed(0)
    return ACTPolicy(act_preset("tiny", **overrides), A, S, _stats())


def _batch(b: int = 4, k: int = 20, h: int = 48, w: int = 64, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.left": torch.rand(b, 3, h, w, generator=g),
        "observation.images.right": torch.rand(b, 3, h, w, generator=g),
        "observation.state": 0.5 + 2.0 * torch.randn(b, S, generator=g),
        "action": 0.3 + 0.5 * torch.randn(b, k, A, generator=g),
        "action_is_pad": torch.zeros(b, k, dtype=torch.bool),
    }


@pytest.fixture
def one_thread():
    # Two threads on a shared 2-core machine spin against the other jobs; one is far steadier.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --------------------------------------------------------------------------------------------
# Hand counts from the architecture.


def _resnet18_by_hand(width: int) -> int:
    """conv weights (no biases) + BatchNorm affine terms of ResNet18 up to layer4."""

    def conv(cin: int, cout: int, k: int) -> int:
        return cin * cout * k * k

    def bn(c: int) -> int:
        return 2 * c

    total = conv(3, width, 7) + bn(width)
    cin = width
    for stage, cout in enumerate((width, 2 * width, 4 * width, 8 * width)):
        for block in range(2):
            stride = 2 if stage > 0 and block == 0 else 1
            total += conv(cin, cout, 3) + bn(cout) + conv(cout, cout, 3) + bn(cout)
            if stride != 1 or cin != cout:
                total += conv(cin, cout, 1) + bn(cout)  # the projection shortcut
            cin = cout
    return total


def test_resnet18_parameter_count_and_layer4_shape():
    # torchvision's resnet18 has 11,689,512 parameters; its fc (512 → 1000) has 513,000.
    assert _resnet18_by_hand(64) == 11_689_512 - 513_000 == 11_176_512
    net = ResNet18(64)
    assert sum(p.numel() for p in net.parameters()) == 11_176_512
    assert all(m.bias is None for m in net.modules() if isinstance(m, torch.nn.Conv2d))
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules()) == 20  # 1 + 8·2 + 3 shortcuts
    with torch.no_grad():
        assert net(torch.rand(2, 3, 64, 96)).shape == (2, 512, 64 // 32, 96 // 32)
    tiny = ResNet18(8)
    assert sum(p.numel() for p in tiny.parameters()) == _resnet18_by_hand(8)
    with torch.no_grad():  # 48 is not a multiple of 32: every stride-2 layer rounds up
        assert tiny(torch.rand(3, 3, 48, 64)).shape == (3, 64, 2, 2)


def test_lerobot_default_parameter_count(capsys):
    d, ff, latent, k = 512, 3200, 32, 100

    def lin(i: int, o: int) -> int:
        return i * o + o

    mha = 4 * d * d + 4 * d  # in_proj (3d × d + 3d) and out_proj (d × d + d)
    ffn = lin(d, ff) + lin(ff, d)
    ln = 2 * d
    enc_layer = mha + ffn + 2 * ln
    dec_layer = 2 * mha + ffn + 3 * ln
    expected = {
        "backbone": _resnet18_by_hand(64),
        "encoder": 4 * enc_layer,  # post-norm: no final LayerNorm
        "decoder": 1 * dec_layer + ln,  # plus the final LayerNorm
        "vae_encoder": 4 * enc_layer,
        "vae_encoder_cls_embed": d,
        "vae_encoder_robot_state_input_proj": lin(S, d),
        "vae_encoder_action_input_proj": lin(A, d),
        "vae_encoder_latent_output_proj": lin(d, 2 * latent),
        "encoder_robot_state_input_proj": lin(S, d),
        "encoder_latent_input_proj": lin(latent, d),
        "encoder_img_feat_input_proj": lin(512, d),  # a 1×1 conv
        "encoder_1d_feature_pos_embed": 2 * d,  # latent and state tokens
        "decoder_pos_embed": k * d,
        "action_head": lin(d, A),
    }
    assert enc_layer == 4_333_184 and dec_layer == 5_384_832
    with torch.device("meta"):
        policy = ACTPolicy(ACTConfig(), A, S, _stats())
    got = {name: sum(p.numel() for p in child.parameters()) for name, child in policy.named_children()}
    assert {n: c for n, c in got.items() if c} == expected
    total = sum(expected.values())
    assert policy.num_parameters() == policy.num_parameters(trainable_only=True) == total == 51_611_911
    groups = policy.get_optim_params()
    assert groups[1]["lr"] == 1e-5 and sum(p.numel() for p in groups[1]["params"]) == 11_176_512
    assert sum(p.numel() for g in groups for p in g["params"]) == total
    with capsys.disabled():
        print(
            f"\nACT (LeRobot defaults, state {S}, action {A}, 2 cameras): {total:,} parameters "
            f"(backbone {expected['backbone']:,}; LeRobot's FrozenBatchNorm2d would make it {total - 9_600:,})"
        )


# --------------------------------------------------------------------------------------------
# Position encodings.


def test_sine_position_encoding_1d_closed_form():
    d = 16
    pe = sine_position_encoding_1d(30, d)
    assert pe.shape == (30, d) and pe.dtype == torch.float32
    for p in (0, 1, 7, 29):
        for i in range(d // 2):
            angle = p / 10000 ** (2 * i / d)
            assert pe[p, 2 * i].item() == pytest.approx(math.sin(angle), abs=1e-6)
            assert pe[p, 2 * i + 1].item() == pytest.approx(math.cos(angle), abs=1e-6)
    policy = _policy()  # the CVAE encoder's [cls, state, action_1..k] positions
    buf = policy.vae_encoder_pos_enc
    assert buf.shape == (1, 2 + 20, 64)
    assert buf[0, 21, 2 * 3].item() == pytest.approx(math.sin(21 / 10000 ** (6 / 64)), abs=1e-6)


def test_sine_position_embedding_2d_closed_form():
    dim, h, w, eps = 8, 3, 5, 1e-6
    pe = SinusoidalPositionEmbedding2d(dim)(torch.zeros(2, 7, h, w))
    assert pe.shape == (1, 2 * dim, h, w)

    def expect(pos: int, n: int, c: int) -> float:
        angle = (pos + 1) / (n + eps) * 2 * math.pi / 10000 ** (2 * (c // 2) / dim)
        return math.sin(angle) if c % 2 == 0 else math.cos(angle)

    for y, x in ((0, 0), (1, 3), (2, 4)):
        for c in range(dim):
            assert pe[0, c, y, x].item() == pytest.approx(expect(y, h, c), abs=1e-6)  # the y half first
            assert pe[0, dim + c, y, x].item() == pytest.approx(expect(x, w, c), abs=1e-6)
    # the last row's position is (almost) 2π: channel 0 is sin(2π·n/(n+eps)) ≈ 0, channel 1 cos ≈ 1
    assert abs(pe[0, 0, h - 1, 0].item()) < 1e-5 and pe[0, 1, h - 1, 0].item() == pytest.approx(1.0, abs=1e-6)


def test_cameras_share_backbone_and_pe_without_camera_embedding():
    # No camera embedding and one PE for both cameras: swapping the cameras only permutes the
    # encoder's memory tokens, which attention cannot see, so the chunk is unchanged.
    policy = _policy().eval()
    batch = _batch(b=2)
    swapped = dict(batch)
    swapped[IMAGE_KEYS[0]], swapped[IMAGE_KEYS[1]] = batch[IMAGE_KEYS[1]], batch[IMAGE_KEYS[0]]
    a, b = policy.predict_chunk(batch), policy.predict_chunk(swapped)
    assert torch.allclose(a, b, atol=1e-5)
    # ... whereas changing one camera's image does change it
    changed = dict(batch)
    changed[IMAGE_KEYS[1]] = torch.rand_like(batch[IMAGE_KEYS[1]])
    assert not torch.allclose(a, policy.predict_chunk(changed), atol=1e-4)


# --------------------------------------------------------------------------------------------
# Loss terms.


def test_kl_divergence_closed_form():
    mu = torch.tensor([[0.0, 1.0, -2.0], [0.5, 0.0, 0.3]])
    log_var = torch.tensor([[0.0, math.log(4.0), -1.0], [0.2, 1.5, 0.0]])
    per_sample = []
    for i in range(2):
        total = 0.0
        for j in range(3):
            sigma = math.exp(log_var[i, j].item() / 2)
            # KL(N(μ, σ²) ‖ N(0, 1)) = log(1/σ) + (σ² + μ²)/2 − 1/2
            total += -math.log(sigma) + (sigma**2 + mu[i, j].item() ** 2) / 2 - 0.5
        per_sample.append(total)
    assert kl_divergence(mu, log_var).item() == pytest.approx(sum(per_sample) / 2, rel=1e-6)
    assert kl_divergence(torch.zeros(4, 8), torch.zeros(4, 8)).item() == 0.0
    # sample 0, dim 1: μ = 1, σ = 2 → log(1/2) + 5/2 − 1/2
    assert kl_divergence(mu[:1, 1:2], log_var[:1, 1:2]).item() == pytest.approx(2 - math.log(2), rel=1e-6)


def test_forward_loss_is_l1_plus_weighted_kl_of_the_cvae_encoder():
    policy = _policy(dropout=0.0).train()
    batch = _batch()
    loss, parts = policy(batch)
    state = policy.normalizer.normalize("observation.state", batch["observation.state"])
    actions = policy.normalizer.normalize("action", batch["action"])
    mu, log_var = policy.encode_latent(state, actions, batch["action_is_pad"])
    assert parts["kld"].item() == pytest.approx(kl_divergence(mu, log_var).item(), rel=1e-5)
    assert loss.item() == pytest.approx(parts["l1"].item() + 10.0 * parts["kld"].item(), rel=1e-6)
    assert parts["kld"].item() > 0
    policy.eval()  # the latent is zeros at inference: no KL term
    with torch.no_grad():
        loss, parts = policy(batch)
    assert parts["kld"].item() == 0.0 and loss.item() == parts["l1"].item()


def test_masked_l1():
    pred = torch.zeros(2, 3, 2)
    target = torch.full((2, 3, 2), 2.0)
    target[0, 1] = torch.tensor([4.0, -6.0])
    is_pad = torch.tensor([[False, False, True], [False, True, True]])
    target[is_pad] = float("nan")  # a padded target may hold anything
    # non-padded steps: (0, 0), (0, 1), (1, 0) → |2|, |2|, |4|, |−6|, |2|, |2| over 6 entries
    assert masked_l1(pred, target, is_pad).item() == pytest.approx(18 / 6)
    # an all-pad row contributes nothing: the first row alone gives the same mean
    all_pad = is_pad.clone()
    all_pad[1] = True
    assert masked_l1(pred, target, all_pad).item() == masked_l1(pred[:1], target[:1], is_pad[:1]).item() == 14 / 4
    assert masked_l1(pred, target, torch.ones(2, 3, dtype=torch.bool)).item() == 0.0


def test_padded_action_values_do_not_change_the_loss():
    policy = _policy(dropout=0.0).train()
    batch = _batch()
    batch["action_is_pad"][0, 12:] = True
    batch["action_is_pad"][2, 3:] = True
    other = dict(batch)
    other["action"] = batch["action"].clone()
    other["action"][batch["action_is_pad"]] = 1e4  # also seen by the CVAE encoder, under the mask
    torch.manual_seed(5)
    loss_a, parts_a = policy(batch)
    torch.manual_seed(5)  # the same reparameterisation noise
    loss_b, parts_b = policy(other)
    assert loss_a.item() == loss_b.item() and parts_a["kld"].item() == parts_b["kld"].item()
    other["action"][1, 0, 0] += 1.0  # a non-padded value does change it
    torch.manual_seed(5)
    assert policy(other)[0].item() != loss_a.item()


# --------------------------------------------------------------------------------------------
# Inference.


def test_predict_chunk_is_deterministic_in_dataset_units():
    policy = _policy().eval()
    batch = _batch(b=3)
    chunk = policy.predict_chunk(batch)
    assert chunk.shape == (3, 20, A)
    assert torch.equal(chunk, policy.predict_chunk(batch))
    # the latent is zeros at inference: the actions in the batch are not looked at
    no_actions = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    assert torch.equal(chunk, policy.predict_chunk(no_actions))
    # dataset units: a zeroed head predicts normalised 0, i.e. the dataset mean; bias 1 → mean + std
    with torch.no_grad():
        policy.action_head.weight.zero_()
        policy.action_head.bias.fill_(1.0)
    mean = torch.tensor(_stats()["action"]["mean"])
    std = torch.tensor(_stats()["action"]["std"])
    assert torch.allclose(policy.predict_chunk(batch), (mean + std).expand(3, 20, A), atol=1e-6)


def test_variants_build_and_run():
    for overrides in ({"pre_norm": True, "feedforward_activation": "gelu"}, {"use_vae": False}):
        policy = _policy(**overrides).train()
        loss, parts = policy(_batch(b=2))
        loss.backward()
        assert torch.isfinite(loss)
        if overrides.get("use_vae") is False:
            assert parts["kld"].item() == 0.0 and not hasattr(policy, "vae_encoder")
        else:
            assert isinstance(policy.encoder.norm, torch.nn.LayerNorm)  # pre-norm's final LayerNorm
    policy = _policy()
    groups = policy.get_optim_params()
    n_backbone = sum(p.numel() for p in policy.backbone.parameters())
    assert sum(p.numel() for p in groups[1]["params"]) == n_backbone
    assert groups[1]["lr"] == 1e-5 and "lr" not in groups[0]
    trainable = sum(p.numel() for p in policy.trainable_parameters())
    assert sum(p.numel() for g in groups for p in g["params"]) == policy.num_parameters() == trainable


def test_tiny_act_overfits_eight_samples(one_thread):
    policy = _policy(dropout=0.0, optimizer_lr_backbone=1e-3).train()
    batch = _batch(b=8, seed=3)
    batch["action_is_pad"][5, 14:] = True
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3, weight_decay=1e-4)
    first, steps = None, 0
    for steps in range(1, 151):  # noqa: B007 (the count is reported)
        loss, parts = policy(batch)
        first = parts["l1"].item() if first is None else first
        if parts["l1"].item() < 0.4 * first:
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert parts["l1"].item() < 0.4 * first, (steps, first, parts["l1"].item())


# --------------------------------------------------------------------------------------------
# Configuration.


def test_presets_and_config_file(tmp_path):
    assert act_preset("lerobot") == ACTConfig()
    tiny = act_preset("tiny")
    assert (tiny.dim_model, tiny.n_heads, tiny.dim_feedforward, tiny.chunk_size, tiny.width) == (64, 4, 128, 20, 8)
    assert (tiny.n_encoder_layers, tiny.n_decoder_layers, tiny.latent_dim, tiny.n_vae_encoder_layers) == (2, 1, 8, 2)
    docs = field_docs(ACTConfig)
    assert set(docs) == {f for f in ACTConfig.__dataclass_fields__} and all(docs.values())
    path = tmp_path / "act.toml"
    path.write_text("chunk_size = 50\nn_action_steps = 1\ntemporal_ensemble_coeff = 0.01\n")
    cfg = load_config(ACTConfig, path)
    cfg.validate()
    assert (cfg.chunk_size, cfg.n_action_steps, cfg.temporal_ensemble_coeff) == (50, 1, 0.01)
    path.write_text("chunk_sizes = 50\n")
    with pytest.raises(OptionError) as err:
        load_config(ACTConfig, path)
    assert str(err.value).startswith(f"{path}: chunk_sizes = 50: unknown key (known: ['chunk_size', ")


BAD_CONFIGS = [
    ({"n_obs_steps": 2}, "n_obs_steps = 2: must be 1 (ACT takes one observation step)"),
    ({"chunk_size": 0}, "chunk_size = 0: must be >= 1"),
    ({"width": 0}, "width = 0: must be >= 1"),
    ({"n_vae_encoder_layers": 0}, "n_vae_encoder_layers = 0: must be >= 1"),
    ({"n_action_steps": 101}, "n_action_steps = 101: must be <= chunk_size (100)"),
    (
        {"temporal_ensemble_coeff": 0.01},
        "n_action_steps = 100: must be 1 when temporal_ensemble_coeff is set (a new chunk every step)",
    ),
    ({"vision_backbone": "resnet50"}, "vision_backbone = 'resnet50': only 'resnet18' is available"),
    (
        {"pretrained_backbone_weights": "ResNet18_Weights.IMAGENET1K_V1"},
        "pretrained_backbone_weights = 'ResNet18_Weights.IMAGENET1K_V1': pretrained weights cannot be loaded "
        "here (no torchvision, no downloads); leave it unset for random init",
    ),
    (
        {"replace_final_stride_with_dilation": True},
        "replace_final_stride_with_dilation = True: ResNet18's BasicBlock does not support dilation",
    ),
    ({"dim_model": 510}, "dim_model = 510: must be a multiple of 4 (sin/cos pairs in each half of the 2-D PE)"),
    ({"n_heads": 7}, "n_heads = 7: must divide dim_model (512)"),
    ({"feedforward_activation": "glu"}, "feedforward_activation = 'glu': must be one of ['relu', 'gelu']"),
    ({"dropout": 1.0}, "dropout = 1.0: must be in [0, 1)"),
    ({"kl_weight": -1.0}, "kl_weight = -1.0: must be a finite number >= 0"),
    ({"optimizer_lr": 0.0}, "optimizer_lr = 0.0: must be a finite number > 0"),
    ({"optimizer_lr_backbone": float("inf")}, "optimizer_lr_backbone = inf: must be a finite number > 0"),
    (
        {"n_action_steps": 1, "temporal_ensemble_coeff": float("nan")},
        "temporal_ensemble_coeff = nan: must be a finite number",
    ),
]


@pytest.mark.parametrize(("overrides", "message"), BAD_CONFIGS)
def test_bad_config_values(overrides, message):
    with pytest.raises(OptionError) as err:
        act_preset("lerobot", **overrides)
    assert str(err.value) == message
    with pytest.raises(OptionError) as err:  # the policy checks a config built by hand too
        ACTPolicy(ACTConfig(**overrides), A, S, _stats())
    assert str(err.value) == message


def test_bad_preset_and_stats():
    with pytest.raises(OptionError) as err:
        act_preset("huge")
    assert str(err.value) == "preset = 'huge': unknown ACT preset (known: ['lerobot', 'tiny'])"
    with pytest.raises(OptionError) as err:
        act_preset("tiny", dim=3)
    assert str(err.value).startswith("dim = 3: unknown ACTConfig field (known: ['chunk_size', ")
    with pytest.raises(ValueError) as verr:
        ACTPolicy(act_preset("tiny"), A, S + 1, _stats())
    assert str(verr.value) == "stats of 'observation.state' have 10 dimensions, the policy expects 11"
    with pytest.raises(KeyError) as kerr:
        ACTPolicy(act_preset("tiny"), A, S, {"action": _stats()["action"]})
    assert kerr.value.args[0] == "no stats for 'observation.state'; the stats hold ['action']"
    policy = _policy().eval()
    batch = _batch(b=2)
    batch["observation.images.right"] = batch["observation.images.right"][:, :1]
    with pytest.raises(ValueError) as verr:
        policy.predict_chunk(batch)
    assert str(verr.value) == "batch['observation.images.right'] has shape (2, 1, 48, 64), expected (2, 3, H, W)"
    batch = _batch(b=2)
    batch["observation.images.right"] = batch["observation.images.right"][..., :32]
    with pytest.raises(ValueError) as verr:
        policy.predict_chunk(batch)
    assert str(verr.value) == "the cameras' images differ in shape: (2, 3, 48, 64) (left) and (2, 3, 48, 32) (right)"
    batch = _batch(b=2)
    batch["action_is_pad"] = batch["action_is_pad"].float()
    with pytest.raises(ValueError) as verr:
        policy.train()(batch)
    assert str(verr.value) == "batch['action_is_pad'] must be bool, got torch.float32"
    with pytest.raises(ValueError) as verr:
        policy.train()(_batch(b=2, k=19))
    assert str(verr.value) == "batch['action'] has shape (2, 19, 7), expected (2, 20, 7)"
