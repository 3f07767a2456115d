"""The fixed sine position encodings of the policies: the 1-D one of ACT's CVAE encoder and the
2-D one (ACT's ``ACTSinusoidalPositionEmbedding2d``) that both ACT's camera features and the SST's
side-by-side token grid use."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

#: ACT's ``ACTSinusoidalPositionEmbedding2d`` constants.
_TEMPERATURE = 10000.0
_EPS = 1e-6


def sine_position_embedding_2d(height: int, width: int, dim: int) -> Tensor:
    """ACT's fixed 2-D sine encoding of an (height, width) grid → (height·width, dim) float32,
    row-major. Positions (1-based) are normalised to (0, 2π]; the first dim/2 channels encode y
    and the last dim/2 encode x, each as [sin(p/T^(0/D)), cos(p/T^(0/D)), sin(p/T^(2/D)), ...]
    with D = dim/2 and T = 10000."""
    half = dim // 2
    ys = torch.arange(1, height + 1, dtype=torch.float32) / (height + _EPS) * (2 * math.pi)
    xs = torch.arange(1, width + 1, dtype=torch.float32) / (width + _EPS) * (2 * math.pi)
    inv_freq = _TEMPERATURE ** (2 * (torch.arange(half, dtype=torch.float32) // 2) / half)

    def encode(p: Tensor) -> Tensor:
        angles = p[:, None] / inv_freq  # (n, half)
        return torch.stack((angles[:, 0::2].sin(), angles[:, 1::2].cos()), dim=-1).flatten(1)

    pe_y = encode(ys)[:, None, :].expand(height, width, half)
    pe_x = encode(xs)[None, :, :].expand(height, width, half)
    return torch.cat((pe_y, pe_x), dim=-1).reshape(height * width, dim)


def sine_position_encoding_1d(n_positions: int, dim: int) -> Tensor:
    """The fixed 1-D sine encoding (Vaswani et al.): (n_positions, dim) float32 with
    ``pe[p, j] = sin(p / 10000^(2⌊j/2⌋/dim))`` at even j and ``cos(…)`` at odd j."""
    pos = torch.arange(n_positions, dtype=torch.float64)[:, None]
    j = torch.arange(dim)
    angle = pos / 10000.0 ** (2 * torch.div(j, 2, rounding_mode="floor") / dim).to(torch.float64)
    return torch.where(j % 2 == 0, torch.sin(angle), torch.cos(angle)).to(torch.float32)


class SinusoidalPositionEmbedding2d(nn.Module):
    """ACT's module form of :func:`sine_position_embedding_2d`: ``dimension`` channels per axis
    (y first, then x), laid out as a (1, 2·dimension, h, w) feature map."""

    def __init__(self, dimension: int):
        super().__init__()
        if dimension % 2:
            raise ValueError(f"the 2-D sine PE needs an even dimension per axis, got {dimension}")
        self.dimension = dimension

    def forward(self, feature_map: Tensor) -> Tensor:
        """``feature_map``: (B, C, h, w) → (1, 2·dimension, h, w) (only its size is used)."""
        h, w = feature_map.shape[-2:]
        pe = sine_position_embedding_2d(h, w, 2 * self.dimension).to(feature_map.device, feature_map.dtype)
        return pe.reshape(h, w, 2 * self.dimension).permute(2, 0, 1)[None]
