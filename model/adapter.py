"""The visual adapter (the authors' ``navsim/agents/worlddrive/worlddrive_adapters.py``): a 1x1-conv MLP
over the two history latent frames.

(B, 2, 16, h, w) -> fold time into channels (B, 32, h, w) -> Conv 32->64, GELU, BatchNorm,
Conv 64->32 -> unfold (B, 2, 16, h, w). No residual. Being 1x1 it works at any resolution, so the
same weights serve the planner (planner size) and the world model (world-model size). It is
trained with TA-DiT and frozen (eval mode, BN statistics fixed) in the planner and rewarder
phases; WorldDrive freezes it in eval mode explicitly (the authors' planner stage freezes it but lets
Lightning's ``train()`` switch BN back to training mode, so its running statistics drift).
"""

from __future__ import annotations

import torch
from torch import nn

from model.layers import ConvMlp
from model.presets import HISTORY_LATENT_FRAMES, LATENT_CHANNELS


class VisualAdapter(nn.Module):
    """History latents (B, 2, 16, h, w) -> adapted latents of the same shape."""

    def __init__(self, hidden: int = 64) -> None:
        super().__init__()
        channels = HISTORY_LATENT_FRAMES * LATENT_CHANNELS
        self.mlp = ConvMlp(channels, hidden, channels)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        batch, frames, channels, height, width = latents.shape
        folded = latents.reshape(batch, frames * channels, height, width)
        return self.mlp(folded).reshape(batch, frames, channels, height, width)
