"""Shared building blocks: MLPs, 2D sin-cos positions and a post-norm transformer decoder on SDPA.

The decoder reproduces ``nn.TransformerDecoder(batch_first=True, norm_first=False, activation=relu)``
layer for layer (self-attention, cross-attention, FFN, each followed by residual + LayerNorm) but
calls ``F.scaled_dot_product_attention`` directly, because on CPU with bf16 autocast at batch > 1
the stock module falls onto a slow path that SDPA avoids (the measurements are in the documentation).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import get_2d_sincos_pos_embed, get_3d_sincos_pos_embed
from torch import nn

from model.presets import DecoderConfig


class Mlp(nn.Sequential):
    """Linear -> GELU -> (LayerNorm) -> Linear (timm ``Mlp`` with ``norm_layer``), as the authors use."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, norm: bool = True) -> None:
        super().__init__(
            nn.Linear(in_dim, hidden),
            nn.GELU(),
            nn.LayerNorm(hidden) if norm else nn.Identity(),
            nn.Linear(hidden, out_dim),
        )


class ConvMlp(nn.Sequential):
    """1x1 conv -> GELU -> BatchNorm2d -> dropout -> 1x1 conv (timm ``Mlp(use_conv=True)``'s layers).

    ``timm_dropout``: timm's own order, 1x1 conv -> GELU -> dropout -> BatchNorm2d -> 1x1 conv ->
    dropout (its ``drop1`` / ``drop2``; the authors' planner ``visual_projector``). Eval outputs are the
    same either way; the module indices of the BatchNorm differ (2, or 3 with ``timm_dropout``).
    """

    def __init__(
        self,
        in_channels: int,
        hidden: int,
        out_channels: int,
        dropout: float = 0.0,
        timm_dropout: bool = False,
    ) -> None:
        if timm_dropout:
            super().__init__(
                nn.Conv2d(in_channels, hidden, 1),
                nn.GELU(),
                nn.Dropout(dropout),
                nn.BatchNorm2d(hidden),
                nn.Conv2d(hidden, out_channels, 1),
                nn.Dropout(dropout),
            )
        else:
            super().__init__(
                nn.Conv2d(in_channels, hidden, 1),
                nn.GELU(),
                nn.BatchNorm2d(hidden),
                nn.Dropout(dropout),
                nn.Conv2d(hidden, out_channels, 1),
            )


def head(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Linear -> ReLU -> Linear, the planner's and rewarder's score heads."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


def sincos_2d(dim: int, height: int, width: int) -> torch.Tensor:
    """(height * width, dim) 2D sin-cos positions, row-major, half the channels per axis (MAE style)."""
    if dim % 4:
        raise ValueError("sin-cos position width must be a multiple of 4")
    quarter = dim // 4
    omega = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter))
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )
    parts = []
    for grid in (xs.reshape(-1), ys.reshape(-1)):
        angles = grid[:, None] * omega[None]
        parts += [torch.sin(angles), torch.cos(angles)]
    return torch.cat(parts, dim=1).float()


def planner_positions_authors(dim: int, height: int, width: int) -> torch.Tensor:
    """(height * width, dim) positions of the planner's visual tokens as the authors build them:
    diffusers ``get_3d_sincos_pos_embed`` over a (width, height) grid of one frame
    (``TrajWorldPlanner._get_positional_embeddings`` in
    ``navsim/agents/worlddrive/worlddrive_planner.py``)."""
    return get_3d_sincos_pos_embed(dim, (width, height), 1, output_type="pt")[0].float()


def query_positions_authors(dim: int, height: int, width: int) -> torch.Tensor:
    """(height * width, dim) positions of the rewarder's future-scene queries as the authors build them:
    diffusers ``get_2d_sincos_pos_embed(dim, (width, height))``, whose grid is rescaled to its base size
    16 per axis (``TrajWorldRefiner._get_positional_embeddings`` in
    ``navsim/agents/worlddrive/worlddrive_refiner.py``)."""
    return get_2d_sincos_pos_embed(dim, (width, height), output_type="pt").float()


class Attention(nn.Module):
    """Multi-head attention on ``F.scaled_dot_product_attention`` (no mask; queries attend to all keys)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, query: torch.Tensor, memory: torch.Tensor, dropout: float = 0.0) -> torch.Tensor:
        """query (B, Q, D), memory (B, N, D) -> (B, Q, D)."""
        batch, num_q, dim = query.shape
        head_dim = dim // self.heads
        q = self.q(query).view(batch, num_q, self.heads, head_dim).transpose(1, 2)
        k, v = self.kv(memory).view(batch, memory.shape[1], 2, self.heads, head_dim).permute(2, 0, 3, 1, 4)
        attended = F.scaled_dot_product_attention(q, k, v, dropout_p=dropout)
        return self.out(attended.transpose(1, 2).reshape(batch, num_q, dim))


class DecoderLayer(nn.Module):
    """Post-norm decoder layer: x = LN(x + SA(x)); x = LN(x + CA(x, mem)); x = LN(x + FFN(x))."""

    def __init__(self, dim: int, heads: int, ffn: int, dropout: float) -> None:
        super().__init__()
        self.self_attention = Attention(dim, heads)
        self.cross_attention = Attention(dim, heads)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn, dim))
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)
        self.dropout = nn.Dropout(dropout)
        self.attention_dropout = dropout

    def self_block(self, x: torch.Tensor) -> torch.Tensor:
        """LN(x + SA(x)): depends on the queries only."""
        p = self.attention_dropout if self.training else 0.0
        return self.norm1(x + self.dropout(self.self_attention(x, x, p)))

    def memory_block(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """LN(x + CA(x, mem)), then LN(x + FFN(x))."""
        p = self.attention_dropout if self.training else 0.0
        x = self.norm2(x + self.dropout(self.cross_attention(x, memory, p)))
        return self.norm3(x + self.dropout(self.ffn(x)))

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        return self.memory_block(self.self_block(x), memory)


class TransformerDecoder(nn.Module):
    """A stack of :class:`DecoderLayer`: queries (B, Q, D) over memory (B, N, D) -> (B, Q, D)."""

    def __init__(self, dim: int, config: DecoderConfig) -> None:
        super().__init__()
        self.layers: list[DecoderLayer] = nn.ModuleList(  # type: ignore[assignment]  # typed items
            DecoderLayer(dim, config.heads, config.ffn, config.dropout) for _ in range(config.layers)
        )

    def first_self_block(self, queries: torch.Tensor) -> torch.Tensor:
        """The first layer's self-attention block of (Q, D) queries -> (Q, D).

        For learned queries that are the same for every input (the planner's anchors, the
        rewarder's future-scene queries) this is a constant of the weights: callers compute it once
        in eval mode and pass it to :meth:`forward`.
        """
        return self.layers[0].self_block(queries[None])[0]

    def forward(
        self, queries: torch.Tensor, memory: torch.Tensor, first_self_block: torch.Tensor | None = None
    ) -> torch.Tensor:
        """queries (B, Q, D), memory (B, N, D) -> (B, Q, D); ``first_self_block`` (Q, D) skips layer 0's
        self-attention (it must equal ``first_self_block(queries[0])``)."""
        x = queries
        for index, layer in enumerate(self.layers):
            if index == 0 and first_self_block is not None:
                x = layer.memory_block(first_self_block.expand(x.shape[0], -1, -1), memory)
            else:
                x = layer(x, memory)
        return x


def init_normal(module: nn.Module, std: float = 0.02) -> None:
    """The authors' init for new modules: Linear/Embedding ~ N(0, 0.02), zero bias, LayerNorm (1, 0)."""
    for sub in module.modules():
        if isinstance(sub, nn.Linear | nn.Embedding):
            nn.init.normal_(sub.weight, 0.0, std)
            if isinstance(sub, nn.Linear) and sub.bias is not None:
                nn.init.zeros_(sub.bias)
        elif isinstance(sub, nn.LayerNorm) and sub.elementwise_affine:
            nn.init.ones_(sub.weight)
            nn.init.zeros_(sub.bias)
