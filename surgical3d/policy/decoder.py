"""The query decoder: k learnable action queries cross-attend the connector's memory tokens and
are read out as an action chunk (POLICY.md §1.1: L blocks of self-attention + cross-attention).

Conventions, following ACT / DETR (LeRobot's ``ACTDecoder``, POLICY.md §2.2):

* The decoder input is zeros; the k learned query embeddings (``query_embed``, an Embedding of
  ``chunk_size`` rows) are added to the queries and keys of self-attention and to the queries of
  cross-attention at every layer.
* Cross-attention keys are memory + its position encoding (the grid's fixed 2-D sine encoding,
  and a learned embedding for the state token); values are the memory alone.
* Post-norm by default (ACT's), pre-norm with ``pre_norm``; a final LayerNorm either way, then a
  Linear head to the action width. The FFN is Linear, ReLU, Linear (ACT's default activation).
* The normalised robot state enters, when ``state_as_token``, as one extra memory token
  (Linear(state_dim → d_model)) placed before the grid tokens of every memory, as ACT orders its
  encoder tokens [latent, state, cameras]. Without it the state is not used.
* With several memories (the ``msc`` connector), layer j of L reads memory ⌊n·j/L⌋ [A].
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .config import PolicyConfig


class QueryDecoderLayer(nn.Module):
    """Self-attention over the queries, cross-attention to the memory, FFN; each with a residual."""

    def __init__(self, d_model: int, n_heads: int, dim_feedforward: int, dropout: float, pre_norm: bool):
        super().__init__()
        self.pre_norm = pre_norm
        self.self_attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(self, x: Tensor, query_pos: Tensor, memory: Tensor, memory_pos: Tensor) -> Tensor:
        """``x`` (B, k, d), ``query_pos`` (1, k, d), ``memory`` (B, M, d), ``memory_pos`` (1|B, M, d)
        → (B, k, d)."""
        h = self.norm1(x) if self.pre_norm else x
        q = h + query_pos
        x = x + self.dropout1(self.self_attn(q, q, h, need_weights=False)[0])
        if not self.pre_norm:
            x = self.norm1(x)
        h = self.norm2(x) if self.pre_norm else x
        attn = self.cross_attn(h + query_pos, memory + memory_pos, memory, need_weights=False)[0]
        x = x + self.dropout2(attn)
        if not self.pre_norm:
            x = self.norm2(x)
        h = self.norm3(x) if self.pre_norm else x
        x = x + self.dropout3(self.linear2(self.dropout(torch.relu(self.linear1(h)))))
        return x if self.pre_norm else self.norm3(x)


class QueryDecoder(nn.Module):
    """``decoder(memories, memory_pos, state)`` → (B, k, action_dim) normalised actions.

    ``memories``: 1 or more (B, M, d_model) tensors (see the module docstring for which layer reads
    which); ``memory_pos`` (1, M, d_model) their shared position encoding; ``state`` (B, state_dim)
    normalised, required when ``config.state_as_token``.
    """

    def __init__(self, config: PolicyConfig, action_dim: int, state_dim: int):
        super().__init__()
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        if config.state_as_token and state_dim < 1:
            raise ValueError(f"state_as_token needs state_dim >= 1, got {state_dim}")
        d = config.d_model
        self.chunk_size = config.chunk_size
        self.action_dim = action_dim
        self.state_dim = state_dim
        self.state_as_token = config.state_as_token
        self.query_embed = nn.Embedding(config.chunk_size, d)
        self.layers = nn.ModuleList(
            QueryDecoderLayer(d, config.n_heads, config.dim_feedforward, config.dropout, config.pre_norm)
            for _ in range(config.n_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.action_head = nn.Linear(d, action_dim)
        if config.state_as_token:
            self.state_proj = nn.Linear(state_dim, d)
            self.state_pos = nn.Parameter(torch.zeros(1, 1, d))
        for p in self.layers.parameters():
            # ACT's xavier init of the transformer weights; the meta device has no values to set.
            if p.dim() > 1 and not p.is_meta:
                nn.init.xavier_uniform_(p)
        if not self.query_embed.weight.is_meta and config.state_as_token:
            nn.init.normal_(self.state_pos)

    def memory_for_layer(self, layer: int, n_memories: int) -> int:
        """Which of ``n_memories`` memories layer ``layer`` cross-attends: ⌊n·layer/L⌋."""
        return n_memories * layer // len(self.layers)

    def forward(self, memories: Sequence[Tensor], memory_pos: Tensor, state: Tensor | None = None) -> Tensor:
        """See the class docstring; returns (B, chunk_size, action_dim)."""
        batch = memories[0].shape[0]
        memory_pos = memory_pos.to(memories[0].dtype)
        if self.state_as_token:
            if state is None or state.shape != (batch, self.state_dim):
                got = None if state is None else tuple(state.shape)
                raise ValueError(f"state must be ({batch}, {self.state_dim}), got {got}")
            token = self.state_proj(state)[:, None, :]
            memories = [torch.cat((token, m), dim=1) for m in memories]
            memory_pos = torch.cat((self.state_pos.to(memory_pos.dtype), memory_pos), dim=1)
        query_pos = self.query_embed.weight[None]
        x = torch.zeros(batch, self.chunk_size, query_pos.shape[-1], dtype=memories[0].dtype, device=query_pos.device)
        for j, layer in enumerate(self.layers):
            x = layer(x, query_pos, memories[self.memory_for_layer(j, len(memories))], memory_pos)
        return self.action_head(self.norm(x))
