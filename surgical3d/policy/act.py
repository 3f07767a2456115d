"""The ACT baseline (Zhao et al. 2023, "Action Chunking with Transformers") for the policy
comparison of issue 17, written from the facts of LeRobot 0.6.1's ``ACTConfig`` / ``ACTPolicy`` /
``ACT`` (field and submodule names, shapes, formulas; docs/POLICY.md §2.1–2.3), not from its code.

The network, in LeRobot's terms:

* a CVAE encoder (training only) over [cls, state, action₁…action_k] with a fixed 1-D sine
  position encoding and the key padding mask from ``action_is_pad``; its cls output gives μ and
  log σ² of the latent, drawn by reparameterisation (zeros at inference and without the VAE);
* a ResNet18 backbone (:mod:`.resnet`, random init, trainable BatchNorm) whose layer4 map is
  projected to ``dim_model`` by a 1×1 conv; both cameras share the backbone and the 2-D sine
  position encoding (no camera embedding, as LeRobot);
* a transformer encoder over [latent, state, cam₁ pixels…, cam₂ pixels…] (learned position
  embeddings for the two 1-D tokens);
* a DETR-style decoder: zero inputs, ``decoder_pos_embed`` as the k queries added at every layer,
  a final LayerNorm and a Linear action head.

Loss: L1 over the non-padded entries of the normalised action chunk plus ``kl_weight`` · KL
(the mean over the batch of the sum over the latent dimensions).

Deviations from LeRobot (stated in every results table):

* the backbone starts from random init (no torchvision, no downloads) and uses ``BatchNorm2d``
  instead of ``FrozenBatchNorm2d`` (:mod:`.resnet`); ``width`` can narrow it for CPU tests;
* the L1 term is the mean over the non-padded entries; LeRobot multiplies by the mask and then
  averages over all B·k·A entries, so its L1 shrinks with the padded fraction of a batch;
* the batch carries the two cameras of the project's contract (``observation.images.left`` and
  ``.right``) rather than ``config.image_features``; there is no ``observation.environment_state``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor, nn

from ..errors import OptionError
from .normalize import EPS, Normalizer
from .position import SinusoidalPositionEmbedding2d, sine_position_encoding_1d
from .resnet import ResNet18

#: The batch keys (shared with the SST policy and the training loop).
IMAGE_KEYS = ("observation.images.left", "observation.images.right")
STATE_KEY = "observation.state"
ACTION_KEY = "action"
PAD_KEY = "action_is_pad"
#: ImageNet mean and std (LeRobot's default ``use_imagenet_stats`` for VISUAL features).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: Feed-forward activations that work with ACT's layers (LeRobot also names "glu", whose halved
#: output does not fit its second Linear).
ACTIVATIONS = ("relu", "gelu")


@dataclass(frozen=True)
class ACTConfig:
    """The ACT baseline's settings: LeRobot 0.6.1's ``ACTConfig`` field names and defaults, plus
    ``width`` (the ResNet width). ``validate()`` checks the rules; :class:`ACTPolicy` calls it."""

    n_obs_steps: int = 1  # observation steps per sample; ACT takes exactly 1
    chunk_size: int = 100  # k: actions predicted per observation (the action chunk)
    n_action_steps: int = 100  # actions run per chunk before the next (<= chunk_size; 1 with ensembling)
    vision_backbone: str = "resnet18"  # image backbone; only resnet18 is written here
    pretrained_backbone_weights: str | None = None  # LeRobot: IMAGENET1K_V1; unset here (random init)
    replace_final_stride_with_dilation: bool = False  # dilate layer4; must be false (BasicBlock)
    width: int = 64  # ResNet18 widths x width/64 (64: the real one; not a LeRobot field)
    pre_norm: bool = False  # LayerNorm before attention/FFN (true) or after the residual sum (false, post-norm)
    dim_model: int = 512  # transformer width (a multiple of 4 for the 2-D sine PE, and of n_heads)
    n_heads: int = 8  # attention heads
    dim_feedforward: int = 3200  # hidden width of the feed-forward layers
    feedforward_activation: str = "relu"  # relu | gelu
    n_encoder_layers: int = 4  # transformer encoder layers
    n_decoder_layers: int = 1  # decoder layers (the original ACT has 7, but a bug there uses only the first)
    use_vae: bool = True  # train with the CVAE encoder and the KL term; false: the latent is always zeros
    latent_dim: int = 32  # CVAE latent dimensions
    n_vae_encoder_layers: int = 4  # CVAE encoder layers
    temporal_ensemble_coeff: float | None = None  # ensembling weights exp(-coeff·i) (ACT: 0.01); unset: off
    dropout: float = 0.1  # dropout in the transformer layers, in [0, 1)
    kl_weight: float = 10.0  # loss = L1 + kl_weight · KL
    optimizer_lr: float = 1e-5  # AdamW learning rate of everything but the backbone
    optimizer_weight_decay: float = 1e-4  # AdamW weight decay
    optimizer_lr_backbone: float = 1e-5  # AdamW learning rate of the backbone

    def validate(self) -> None:
        """Raise :class:`OptionError` (``key = value: rule``) at the first broken rule."""
        if self.n_obs_steps != 1:
            raise OptionError("n_obs_steps", self.n_obs_steps, "must be 1 (ACT takes one observation step)")
        positive = (
            "chunk_size",
            "n_action_steps",
            "width",
            "dim_model",
            "n_heads",
            "dim_feedforward",
            "n_encoder_layers",
            "n_decoder_layers",
            "latent_dim",
            "n_vae_encoder_layers",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise OptionError(name, getattr(self, name), "must be >= 1")
        if self.n_action_steps > self.chunk_size:
            raise OptionError("n_action_steps", self.n_action_steps, f"must be <= chunk_size ({self.chunk_size})")
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise OptionError(
                "n_action_steps",
                self.n_action_steps,
                "must be 1 when temporal_ensemble_coeff is set (a new chunk every step)",
            )
        if self.vision_backbone != "resnet18":
            raise OptionError("vision_backbone", self.vision_backbone, "only 'resnet18' is available")
        if self.pretrained_backbone_weights is not None:
            raise OptionError(
                "pretrained_backbone_weights",
                self.pretrained_backbone_weights,
                "pretrained weights cannot be loaded here (no torchvision, no downloads); leave it unset for random init",
            )
        if self.replace_final_stride_with_dilation:
            raise OptionError(
                "replace_final_stride_with_dilation", True, "ResNet18's BasicBlock does not support dilation"
            )
        if self.dim_model % 4:
            raise OptionError(
                "dim_model", self.dim_model, "must be a multiple of 4 (sin/cos pairs in each half of the 2-D PE)"
            )
        if self.dim_model % self.n_heads:
            raise OptionError("n_heads", self.n_heads, f"must divide dim_model ({self.dim_model})")
        if self.feedforward_activation not in ACTIVATIONS:
            raise OptionError(
                "feedforward_activation", self.feedforward_activation, f"must be one of {list(ACTIVATIONS)}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise OptionError("dropout", self.dropout, "must be in [0, 1)")
        for name in ("kl_weight", "optimizer_weight_decay"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise OptionError(name, getattr(self, name), "must be a finite number >= 0")
        for name in ("optimizer_lr", "optimizer_lr_backbone"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise OptionError(name, getattr(self, name), "must be a finite number > 0")
        coeff = self.temporal_ensemble_coeff
        if coeff is not None and not math.isfinite(coeff):
            raise OptionError("temporal_ensemble_coeff", coeff, "must be a finite number")


_PRESETS: dict[str, ACTConfig] = {
    "lerobot": ACTConfig(),
    "tiny": ACTConfig(
        chunk_size=20,
        n_action_steps=20,
        width=8,
        dim_model=64,
        n_heads=4,
        dim_feedforward=128,
        n_encoder_layers=2,
        n_decoder_layers=1,
        latent_dim=8,
        n_vae_encoder_layers=2,
    ),
}


def act_preset(name: str, **overrides: Any) -> ACTConfig:
    """The named ACT configuration: ``lerobot`` (LeRobot 0.6.1's defaults) or ``tiny`` (CPU
    tests), with ``overrides`` of its fields; validated."""
    if name not in _PRESETS:
        raise OptionError("preset", name, f"unknown ACT preset (known: {sorted(_PRESETS)})")
    known = {f.name for f in fields(ACTConfig)}
    for key in overrides:
        if key not in known:
            raise OptionError(key, overrides[key], f"unknown ACTConfig field (known: {sorted(known)})")
    config = replace(_PRESETS[name], **overrides)
    config.validate()
    return config


# --------------------------------------------------------------------------------------------
# Transformer layers (batch-first: (B, S, D)).


def _activation(name: str) -> nn.Module:
    return nn.ReLU() if name == "relu" else nn.GELU()


class ACTEncoderLayer(nn.Module):
    """Self-attention (position embedding added to queries and keys) and a feed-forward block,
    each with a residual; LayerNorm after the sum (post-norm) or before the block (pre-norm)."""

    def __init__(self, config: ACTConfig):
        super().__init__()
        d, ff = config.dim_model, config.dim_feedforward
        self.self_attn = nn.MultiheadAttention(d, config.n_heads, dropout=config.dropout, batch_first=True)
        self.linear1, self.linear2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout, self.dropout1, self.dropout2 = (nn.Dropout(config.dropout) for _ in range(3))
        self.activation = _activation(config.feedforward_activation)
        self.pre_norm = config.pre_norm

    def forward(self, x: Tensor, pos_embed: Tensor | None = None, key_padding_mask: Tensor | None = None) -> Tensor:
        skip = x
        if self.pre_norm:
            x = self.norm1(x)
        qk = x if pos_embed is None else x + pos_embed
        x = self.self_attn(qk, qk, x, key_padding_mask=key_padding_mask, need_weights=False)[0]
        x = skip + self.dropout1(x)
        if self.pre_norm:
            skip, x = x, self.norm2(x)
        else:
            x = self.norm1(x)
            skip = x
        x = self.linear2(self.dropout(self.activation(self.linear1(x))))
        x = skip + self.dropout2(x)
        return x if self.pre_norm else self.norm2(x)


class ACTEncoder(nn.Module):
    """``n_layers`` encoder layers, with a final LayerNorm only in the pre-norm variant."""

    def __init__(self, config: ACTConfig, n_layers: int):
        super().__init__()
        self.layers = nn.ModuleList(ACTEncoderLayer(config) for _ in range(n_layers))
        self.norm: nn.Module = nn.LayerNorm(config.dim_model) if config.pre_norm else nn.Identity()

    def forward(self, x: Tensor, pos_embed: Tensor | None = None, key_padding_mask: Tensor | None = None) -> Tensor:
        """``x``: (B, S, D), ``pos_embed``: (1 or B, S, D), ``key_padding_mask``: (B, S) bool, True = ignore."""
        for layer in self.layers:
            x = layer(x, pos_embed=pos_embed, key_padding_mask=key_padding_mask)
        return self.norm(x)


class ACTDecoderLayer(nn.Module):
    """Self-attention over the queries, cross-attention to the encoder output, feed-forward;
    the query position embedding is added to the queries (and keys) of both attentions and the
    encoder's position embedding to the cross-attention keys."""

    def __init__(self, config: ACTConfig):
        super().__init__()
        d, ff = config.dim_model, config.dim_feedforward
        self.self_attn = nn.MultiheadAttention(d, config.n_heads, dropout=config.dropout, batch_first=True)
        self.multihead_attn = nn.MultiheadAttention(d, config.n_heads, dropout=config.dropout, batch_first=True)
        self.linear1, self.linear2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout, self.dropout1, self.dropout2, self.dropout3 = (nn.Dropout(config.dropout) for _ in range(4))
        self.activation = _activation(config.feedforward_activation)
        self.pre_norm = config.pre_norm

    def _norm(self, norm: nn.Module, x: Tensor) -> tuple[Tensor, Tensor]:
        # (skip, input of the next block)
        if self.pre_norm:
            return x, norm(x)
        x = norm(x)
        return x, x

    def forward(self, x: Tensor, memory: Tensor, query_pos: Tensor, memory_pos: Tensor) -> Tensor:
        skip = x
        if self.pre_norm:
            x = self.norm1(x)
        q = x + query_pos
        x = skip + self.dropout1(self.self_attn(q, q, x, need_weights=False)[0])
        skip, x = self._norm(self.norm2 if self.pre_norm else self.norm1, x)
        x = self.multihead_attn(x + query_pos, memory + memory_pos, memory, need_weights=False)[0]
        x = skip + self.dropout2(x)
        skip, x = self._norm(self.norm3 if self.pre_norm else self.norm2, x)
        x = skip + self.dropout3(self.linear2(self.dropout(self.activation(self.linear1(x)))))
        return x if self.pre_norm else self.norm3(x)


class ACTDecoder(nn.Module):
    """``n_decoder_layers`` decoder layers followed by a LayerNorm."""

    def __init__(self, config: ACTConfig):
        super().__init__()
        self.layers = nn.ModuleList(ACTDecoderLayer(config) for _ in range(config.n_decoder_layers))
        self.norm = nn.LayerNorm(config.dim_model)

    def forward(self, x: Tensor, memory: Tensor, query_pos: Tensor, memory_pos: Tensor) -> Tensor:
        """``x``: (B, k, D); ``memory``: (B, S, D); ``query_pos``: (1, k, D); ``memory_pos``: (1, S, D)."""
        for layer in self.layers:
            x = layer(x, memory, query_pos, memory_pos)
        return self.norm(x)


# --------------------------------------------------------------------------------------------
# Loss terms.


def kl_divergence(mu: Tensor, log_sigma_x2: Tensor) -> Tensor:
    """KL(N(μ, σ²) ‖ N(0, I)) summed over the latent dimensions and averaged over the batch;
    ``mu``, ``log_sigma_x2`` (= log σ²): (B, latent_dim)."""
    return (-0.5 * (1 + log_sigma_x2 - mu.pow(2) - log_sigma_x2.exp())).sum(-1).mean()


def masked_l1(pred: Tensor, target: Tensor, is_pad: Tensor) -> Tensor:
    """Mean |pred − target| over the entries of non-padded steps; ``pred``, ``target``:
    (B, k, A), ``is_pad``: (B, k) bool. Zero when every step is padded."""
    valid = (~is_pad).unsqueeze(-1).expand_as(pred)
    # where, not a product with the mask: a padded target may hold anything, nan included
    err = torch.where(valid, (pred - target).abs(), torch.zeros_like(pred))
    return err.sum() / valid.sum().clamp_min(1)


# --------------------------------------------------------------------------------------------
# The policy.


class ACTPolicy(nn.Module):
    """ACT over the project's batch contract (module docstring). ``stats``: the dataset's
    ``{key: {"mean", "std"}}`` for ``observation.state`` (state_dim) and ``action`` (action_dim)."""

    image_mean: Tensor  # (1, 3, 1, 1) buffers: ImageNet statistics
    image_std: Tensor
    vae_encoder_pos_enc: Tensor  # (1, 2 + k, D) buffer: the CVAE encoder's 1-D sine PE

    def __init__(self, config: ACTConfig, action_dim: int, state_dim: int, stats: Mapping[str, Mapping[str, object]]):
        super().__init__()
        config.validate()
        if action_dim < 1 or state_dim < 1:
            raise ValueError(f"action_dim and state_dim must be >= 1, got {action_dim} and {state_dim}")
        self.config, self.action_dim, self.state_dim = config, action_dim, state_dim
        self.normalizer = Normalizer(stats, (STATE_KEY, ACTION_KEY))
        for key, dim in ((STATE_KEY, state_dim), (ACTION_KEY, action_dim)):
            n = int(torch.as_tensor(stats[key]["mean"]).numel())
            if n != dim:
                raise ValueError(f"stats of {key!r} have {n} dimensions, the policy expects {dim}")
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

        d, k, latent = config.dim_model, config.chunk_size, config.latent_dim
        if config.use_vae:
            self.vae_encoder = ACTEncoder(config, config.n_vae_encoder_layers)
            self.vae_encoder_cls_embed = nn.Embedding(1, d)
            self.vae_encoder_robot_state_input_proj = nn.Linear(state_dim, d)
            self.vae_encoder_action_input_proj = nn.Linear(action_dim, d)
            self.vae_encoder_latent_output_proj = nn.Linear(d, 2 * latent)
            # [cls, state, action_1..k]
            self.register_buffer("vae_encoder_pos_enc", sine_position_encoding_1d(2 + k, d)[None])
        self.backbone = ResNet18(config.width)
        self.encoder = ACTEncoder(config, config.n_encoder_layers)
        self.decoder = ACTDecoder(config)
        self.encoder_robot_state_input_proj = nn.Linear(state_dim, d)
        self.encoder_latent_input_proj = nn.Linear(latent, d)
        self.encoder_img_feat_input_proj = nn.Conv2d(self.backbone.out_channels, d, kernel_size=1)
        self.encoder_1d_feature_pos_embed = nn.Embedding(2, d)  # [latent, state]
        self.encoder_cam_feat_pos_embed = SinusoidalPositionEmbedding2d(d // 2)
        self.decoder_pos_embed = nn.Embedding(k, d)
        self.action_head = nn.Linear(d, action_dim)
        # DETR's init of the transformer weight matrices.
        for p in [*self.encoder.parameters(), *self.decoder.parameters()]:
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    # ---- batch handling

    def _check_batch(self, batch: Mapping[str, Tensor], with_actions: bool) -> int:
        keys = (*IMAGE_KEYS, STATE_KEY, *((ACTION_KEY, PAD_KEY) if with_actions else ()))
        missing = [key for key in keys if key not in batch]
        if missing:
            raise KeyError(f"the batch lacks {missing}; it has {sorted(batch)}")
        b = batch[STATE_KEY].shape[0]
        expect: dict[str, tuple[int, ...]] = {STATE_KEY: (b, self.state_dim)}
        if with_actions:
            expect[ACTION_KEY] = (b, self.config.chunk_size, self.action_dim)
            expect[PAD_KEY] = (b, self.config.chunk_size)
        for key, shape in expect.items():
            if tuple(batch[key].shape) != shape:
                raise ValueError(f"batch[{key!r}] has shape {tuple(batch[key].shape)}, expected {shape}")
        for key in IMAGE_KEYS:
            shape = tuple(batch[key].shape)
            if len(shape) != 4 or shape[:2] != (b, 3):
                raise ValueError(f"batch[{key!r}] has shape {shape}, expected ({b}, 3, H, W)")
        left, right = (tuple(batch[key].shape) for key in IMAGE_KEYS)
        if left != right:
            raise ValueError(f"the cameras' images differ in shape: {left} (left) and {right} (right)")
        if with_actions and batch[PAD_KEY].dtype != torch.bool:
            raise ValueError(f"batch[{PAD_KEY!r}] must be bool, got {batch[PAD_KEY].dtype}")
        return b

    def _image_tokens(self, images: list[Tensor]) -> tuple[list[Tensor], list[Tensor]]:
        """Per camera, (B, 3, H, W) in [0, 1] → tokens (B, h·w, D) and their 2-D PE (1, h·w, D),
        row-major. The cameras go through the backbone as one batch of 2B (the same weights, and
        one set of BatchNorm batch statistics in train mode)."""
        x = (torch.cat(images) - self.image_mean) / (self.image_std + EPS)
        feat = self.backbone(x)
        pe = self.encoder_cam_feat_pos_embed(feat).flatten(2).transpose(1, 2)
        tokens = self.encoder_img_feat_input_proj(feat).flatten(2).transpose(1, 2)
        return list(tokens.chunk(len(images))), [pe] * len(images)

    def encode_latent(self, state: Tensor, actions: Tensor, is_pad: Tensor) -> tuple[Tensor, Tensor]:
        """The CVAE encoder: normalised ``state`` (B, S), ``actions`` (B, k, A), ``is_pad`` (B, k)
        → μ and log σ², each (B, latent_dim)."""
        b = state.shape[0]
        tokens = torch.cat(
            [
                self.vae_encoder_cls_embed.weight.expand(b, 1, -1),
                self.vae_encoder_robot_state_input_proj(state)[:, None],
                self.vae_encoder_action_input_proj(actions),
            ],
            dim=1,
        )
        mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=is_pad.device), is_pad], dim=1)
        cls_out = self.vae_encoder(tokens, pos_embed=self.vae_encoder_pos_enc, key_padding_mask=mask)[:, 0]
        params = self.vae_encoder_latent_output_proj(cls_out)
        latent = self.config.latent_dim
        return params[:, :latent], params[:, latent:]

    def forward_chunk(
        self, batch: Mapping[str, Tensor], sample_latent: bool
    ) -> tuple[Tensor, tuple[Tensor, Tensor] | None]:
        """The normalised action chunk (B, k, A) and, when the latent was drawn from the CVAE
        encoder (``sample_latent`` and ``use_vae``), its (μ, log σ²); otherwise the latent is zeros."""
        b = self._check_batch(batch, with_actions=sample_latent and self.config.use_vae)
        state = self.normalizer.normalize(STATE_KEY, batch[STATE_KEY])
        dist = None
        if sample_latent and self.config.use_vae:
            actions = self.normalizer.normalize(ACTION_KEY, batch[ACTION_KEY])
            mu, log_sigma_x2 = self.encode_latent(state, actions, batch[PAD_KEY])
            latent = mu + (0.5 * log_sigma_x2).exp() * torch.randn_like(mu)
            dist = (mu, log_sigma_x2)
        else:
            latent = state.new_zeros(b, self.config.latent_dim)
        tokens = [self.encoder_latent_input_proj(latent)[:, None], self.encoder_robot_state_input_proj(state)[:, None]]
        pos = [self.encoder_1d_feature_pos_embed.weight[None]]
        cam_tokens, cam_pos = self._image_tokens([batch[key] for key in IMAGE_KEYS])
        tokens += cam_tokens
        pos += cam_pos
        memory_pos = torch.cat(pos, dim=1)
        memory = self.encoder(torch.cat(tokens, dim=1), pos_embed=memory_pos)
        queries = self.decoder_pos_embed.weight[None]
        x = memory.new_zeros(b, self.config.chunk_size, self.config.dim_model)
        x = self.decoder(x, memory, query_pos=queries, memory_pos=memory_pos)
        return self.action_head(x), dist

    # ---- public API (shared with SSTPolicy)

    def forward(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The training loss: L1 over non-padded entries of the normalised chunk + kl_weight · KL,
        and ``{"l1", "kld"}`` (detached scalars). The latent is drawn from the CVAE encoder in
        train mode; in eval mode (or without the VAE) it is zeros and ``kld`` is 0."""
        self._check_batch(batch, with_actions=True)
        pred, dist = self.forward_chunk(batch, sample_latent=self.training)
        target = self.normalizer.normalize(ACTION_KEY, batch[ACTION_KEY])
        l1 = masked_l1(pred, target, batch[PAD_KEY])
        kld = kl_divergence(*dist) if dist is not None else pred.new_zeros(())
        loss = l1 + self.config.kl_weight * kld
        return loss, {"l1": l1.detach(), "kld": kld.detach()}

    @torch.no_grad()
    def predict_chunk(self, batch: Mapping[str, Tensor]) -> Tensor:
        """The action chunk (B, k, A) in dataset units, with the latent at zeros (call ``eval()``
        first for deterministic output: dropout and BatchNorm follow the module's mode)."""
        pred, _ = self.forward_chunk(batch, sample_latent=False)
        return self.normalizer.unnormalize(ACTION_KEY, pred)

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        """Every parameter that takes gradients (all of ACT: its backbone is trained too)."""
        return (p for p in self.parameters() if p.requires_grad)

    def num_parameters(self, trainable_only: bool = False) -> int:
        """The number of parameter elements (buffers such as normalisation stats excluded)."""
        params = self.trainable_parameters() if trainable_only else self.parameters()
        return sum(p.numel() for p in params)

    def get_optim_params(self) -> list[dict[str, Any]]:
        """AdamW parameter groups: everything but the backbone (the optimiser's lr,
        ``optimizer_lr``), and the backbone with its own ``lr = optimizer_lr_backbone``."""
        rest: list[nn.Parameter] = []
        backbone: list[nn.Parameter] = []
        for name, p in self.named_parameters():
            if p.requires_grad:
                (backbone if name.startswith("backbone.") else rest).append(p)
        return [{"params": rest}, {"params": backbone, "lr": self.config.optimizer_lr_backbone}]
