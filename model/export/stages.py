"""The plan path's three stages as plain ``nn.Module`` s with tensor inputs and outputs, for export.

``WorldDrive.plan`` is encoders -> planner -> top-k -> rewarder. An exported runtime replaces the
three networks and keeps the top-k selection in PyTorch (a few hundred values; the selection rule
is then the same code for every runtime):

- :class:`EncoderStage`: frames (B, 4, 3, H, W) -> adapted history latents (B, 2, 16, h, w). The
  all-zero padding chunk's encoder output and conv cache are constants of the weights
  (``model.vae``): they are computed once here and become constants of the graph, so the graph
  encodes only the 4 real frames, as the eager path does (with ``history_single_chunk``, the
  ``paper`` preset's, the graph encodes the whole 8-frame clip, as eager does).
- :class:`PlannerStage`: adapted latents, ego status (B, 8) -> the :class:`PlannerOutput` fields.
  The anchor queries and the first decoder self-attention block are weight-only constants too.
- :class:`RewarderStage`: planner visual tokens (B, T, d), the top-k anchors and offsets
  (B, K, 8, 3) -> rewards (B, K). Only the rewards are outputs, so the distillation branch
  (``latent_proj`` of every future-scene query), which planning never reads, is not in the graph.

Each stage computes exactly what the eager step computes, at fp32 (tested); the batch axis (and K)
stay free. Build them from a model in eval mode; they read its weights when called, so an export
made from them holds the weights of that moment.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import fields

import torch
from torch import nn

from model.planner import PlannerOutput
from model.vae import _map_cache
from model.worlddrive import WorldDrive

PLANNER_OUTPUTS = tuple(f.name for f in fields(PlannerOutput))
STAGE_NAMES = ("encoders", "planner", "rewarder")


@contextlib.contextmanager
def fp32(model: WorldDrive) -> Iterator[None]:
    """Run ``model`` without bf16 autocast inside the block, restoring its knobs after (unlike
    ``set_autocast``, this keeps the model's traced graphs and runtime)."""
    saved = (model.vae.autocast_bf16, model.network_bf16)
    model.vae.autocast_bf16, model.network_bf16 = False, False
    try:
        yield
    finally:
        model.vae.autocast_bf16, model.network_bf16 = saved


class EncoderStage(nn.Module):
    """frames (B, 4, 3, H, W) in [-1, 1] -> adapted history latents (B, 2, 16, H/8, W/8)."""

    def __init__(self, model: WorldDrive) -> None:
        super().__init__()
        if model.training:
            raise ValueError("build export stages from a model in eval mode")
        self.vae = model.vae
        self.adapter = model.adapter
        height, width = model.planner_image_size
        probe = torch.zeros(1, 4, 3, height, width, device=model.device)
        with fp32(model), torch.no_grad():
            moments, cache = model.vae._padding_state(probe)
        # Plain attributes, not buffers: a trace records them as constants of the graph.
        self._padding_moments = moments.float()
        self._padding_cache = cache
        self.training = False

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if self.vae.single_chunk_history:  # the authors' one 8-frame chunk: nothing to cache
            clip = torch.cat([torch.zeros_like(frames), frames], dim=1).transpose(1, 2)
            moments, _ = self.vae.vae.encoder(clip)
            latents = self.vae._to_latents(moments.float(), sample=False, generator=None)
            return self.adapter(latents).float()
        batch = frames.shape[0]
        cache = _map_cache(self._padding_cache, lambda t: t.expand(batch, *t.shape[1:]))
        clip = frames.transpose(1, 2)  # (B, 3, 4, H, W)
        real_moments, _ = self.vae.vae.encoder(clip, conv_cache=cache)
        padding = self._padding_moments.expand(batch, -1, -1, -1, -1)
        moments = torch.cat([padding, real_moments.float()], dim=2)
        latents = self.vae._to_latents(moments, sample=False, generator=None)
        return self.adapter(latents).float()


class PlannerStage(nn.Module):
    """adapted (B, 2, 16, h, w), ego_status (B, 8) -> the PlannerOutput fields, in PLANNER_OUTPUTS order."""

    def __init__(self, model: WorldDrive) -> None:
        super().__init__()
        if model.training:
            raise ValueError("build export stages from a model in eval mode")
        self.planner = model.planner
        self.training = False

    def forward(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.planner(adapted, ego_status)
        return tuple(getattr(out, name).float() for name in PLANNER_OUTPUTS)


class RewarderStage(nn.Module):
    """visual_tokens (B, T, d), anchors and offsets (B, K, 8, 3) -> rewards (B, K)."""

    def __init__(self, model: WorldDrive) -> None:
        super().__init__()
        if model.training:
            raise ValueError("build export stages from a model in eval mode")
        self.trajectory_encoder = model.candidate_encoder
        self.rewarder = model.rewarder
        self.training = False

    def forward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        tokens = self.trajectory_encoder.encode_candidates(anchors, offsets)
        return self.rewarder(visual_tokens, tokens).rewards.float()


def build_stages(model: WorldDrive) -> dict[str, nn.Module]:
    """The three stages of ``model``, keyed by STAGE_NAMES."""
    return {"encoders": EncoderStage(model), "planner": PlannerStage(model), "rewarder": RewarderStage(model)}


def example_inputs(model: WorldDrive, batch: int, k: int) -> dict[str, tuple[torch.Tensor, ...]]:
    """Inputs of each stage for ``batch`` rows and ``k`` candidates (for tracing): zeros, except the
    planner's and rewarder's, which come from running the stages before them."""
    height, width = model.planner_image_size
    frames = torch.zeros(batch, 4, 3, height, width, device=model.device)
    ego = torch.zeros(batch, 8, device=model.device)
    stages = build_stages(model)
    with fp32(model), torch.no_grad():
        adapted = stages["encoders"](frames)
        planner = dict(zip(PLANNER_OUTPUTS, stages["planner"](adapted, ego), strict=True))
    anchors = model.anchors[:k][None].expand(batch, -1, -1, -1).contiguous()
    offsets = torch.zeros_like(anchors)
    return {
        "encoders": (frames,),
        "planner": (adapted, ego),
        "rewarder": (planner["visual_tokens"], anchors, offsets),
    }
