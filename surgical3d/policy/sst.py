"""``SSTPolicy``: a frozen geometry transformer's multi-level tokens of the stereo pair → a
connector → the query decoder → a chunk of k actions (POLICY.md §1.1, §5.3).

Batch contract (shared with the ACT baseline and the training loop): ``observation.images.left``
and ``observation.images.right`` (B, 3, H, W) float in [0, 1]; ``observation.state`` (B, S) in
dataset units; for training ``action`` (B, k, A) in dataset units and ``action_is_pad`` (B, k)
bool. State and action are MEAN_STD-normalised inside the policy (:class:`Normalizer`); the loss
is the paper's MSE, over the non-padded chunk entries, in normalised action space.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from ..model.network import GeometryTransformer, build
from .config import PolicyConfig
from .connector import connectors
from .decoder import QueryDecoder
from .normalize import Normalizer

LEFT = "observation.images.left"
RIGHT = "observation.images.right"
STATE = "observation.state"
ACTION = "action"
IS_PAD = "action_is_pad"

#: Per-view token levels (encoder output, then decoder layers L/2, 3L/4, L): left, right.
Tokens = tuple[list[Tensor], list[Tensor]]


class SSTPolicy(nn.Module):
    """The SST policy. ``stats`` is a dataset's stats dict ``{key: {"mean", "std", ...}}`` holding
    ``action`` (and ``observation.state`` when the state is used); ``geometry`` is built from
    ``config.geometry_preset`` (random init) when None, e.g. pass a ``model.load_checkpoint`` result.
    """

    def __init__(
        self,
        config: PolicyConfig,
        action_dim: int,
        state_dim: int,
        stats: Mapping[str, Mapping[str, object]],
        geometry: GeometryTransformer | None = None,
    ):
        super().__init__()
        self.config = config
        self.action_dim, self.state_dim = int(action_dim), int(state_dim)
        self.geometry = build(config.geometry_preset) if geometry is None else geometry
        geo = self.geometry.config
        if any(v % geo.patch_size for v in config.image_size):
            raise ValueError(f"image_size {config.image_size} is not a multiple of the geometry patch {geo.patch_size}")
        self.grid = (config.image_size[0] // geo.patch_size, config.image_size[1] // geo.patch_size)
        keys = (STATE, ACTION) if config.state_as_token else (ACTION,)
        self.normalizer = Normalizer(stats, keys)
        for key, dim in ((ACTION, self.action_dim), (STATE, self.state_dim)):
            width = np.asarray(stats[key]["mean"]).size if key in keys else dim
            if width != dim:
                raise ValueError(f"stats of {key!r} have {width} dimensions, the policy {dim}")
        level_dims = (geo.enc_embed_dim, geo.dec_embed_dim, geo.dec_embed_dim, geo.dec_embed_dim)
        self.connector = connectors.build(config, level_dims, self.grid)
        self.decoder = QueryDecoder(config, self.action_dim, self.state_dim)
        if config.freeze_geometry:
            self.geometry.eval()
            self.geometry.requires_grad_(False)

    def train(self, mode: bool = True) -> SSTPolicy:
        """Set the training mode of the policy; a frozen geometry transformer stays in eval mode."""
        super().train(mode)
        if self.config.freeze_geometry:
            self.geometry.eval()
        return self

    # ----------------------------------------------------------------------------------------

    def backbone_tokens(self, left: Tensor, right: Tensor) -> Tokens:
        """Stereo images (B, 3, H, W) in [0, 1], (H, W) = ``config.image_size`` → the 4 token
        levels (B, h·w, C_l) of each view; computed without gradients when the geometry is frozen.
        The result may be cached per frame and passed as ``tokens`` to :meth:`forward`."""
        for name, img in (("left", left), ("right", right)):
            if img.ndim != 4 or img.shape[1] != 3 or tuple(img.shape[-2:]) != self.config.image_size:
                raise ValueError(
                    f"{name} images must be (B, 3, {self.config.image_size[0]}, {self.config.image_size[1]}),"
                    f" got {tuple(img.shape)}"
                )
        shape = torch.tensor([list(self.config.image_size)] * left.shape[0], dtype=torch.int64)
        view1 = {"img": 2 * left - 1, "true_shape": shape}
        view2 = {"img": 2 * right - 1, "true_shape": shape}
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.config.freeze_geometry):
            return self.geometry.multilevel_tokens(view1, view2)

    def _predict_normalized(self, batch: Mapping[str, Tensor], tokens: Tokens | None) -> Tensor:
        if tokens is None:
            tokens = self.backbone_tokens(batch[LEFT], batch[RIGHT])
        left, right = tokens
        memories = self.connector(left, right)
        state = self.normalizer.normalize(STATE, batch[STATE]) if self.config.state_as_token else None
        return self.decoder(memories, self.connector.pos_embed, state)

    def forward(self, batch: Mapping[str, Tensor], tokens: Tokens | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """The training loss: MSE between the predicted and the target chunk in normalised action
        space, averaged over the entries whose ``action_is_pad`` is False (all, without the key);
        returns (loss, {"mse": ..., "l1": ...}) with detached metrics. ``tokens``: cached
        :meth:`backbone_tokens` of the batch's images (then the images are not read)."""
        pred = self._predict_normalized(batch, tokens)
        target = self.normalizer.normalize(ACTION, batch[ACTION].to(pred.dtype))
        if target.shape != pred.shape:
            raise ValueError(f"action must be {tuple(pred.shape)}, got {tuple(batch[ACTION].shape)}")
        pad = batch.get(IS_PAD)
        valid = torch.ones(pred.shape[:2], dtype=torch.bool, device=pred.device) if pad is None else ~pad.bool()
        weight = valid[..., None].to(pred.dtype)
        count = (weight.sum() * self.action_dim).clamp_min(1)
        diff = pred - target
        mse = (diff.square() * weight).sum() / count
        l1 = (diff.abs() * weight).sum() / count
        return mse, {"mse": mse.detach(), "l1": l1.detach()}

    @torch.no_grad()
    def predict_chunk(self, batch: Mapping[str, Tensor], tokens: Tokens | None = None) -> Tensor:
        """The next k actions (B, k, A) in dataset units. Call ``eval()`` first for inference."""
        return self.normalizer.unnormalize(ACTION, self._predict_normalized(batch, tokens))

    # ----------------------------------------------------------------------------------------

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters an optimiser should update: those with ``requires_grad``, so never the
        geometry transformer's when ``freeze_geometry`` (the connector, the decoder)."""
        return (p for p in self.parameters() if p.requires_grad)

    def num_parameters(self, trainable_only: bool = False) -> int:
        """Number of parameter values, all or only :meth:`trainable_parameters`."""
        params = self.trainable_parameters() if trainable_only else self.parameters()
        return sum(p.numel() for p in params)
