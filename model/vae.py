"""The frozen CogVideoX 3D causal VAE (diffusers ``AutoencoderKLCogVideoX``) as WorldDrive uses it.

History (as the authors' ``navsim/agents/worlddrive/worlddrive_features.py`` prepares it): the 4
history frames (t = -1.5 .. 0 s) are prefixed with 4 all-zero
frames into an 8-frame clip, which encodes to 2 latent frames. We encode that clip as two causal
chunks of 4 frames joined by CogVideoX's conv cache: exactly ``vae.encode(clip)`` with
``num_sample_frames_batch_size = 4`` (see :meth:`CogVideoXVAE.encode_history_reference`). The first
chunk is all zeros, so its latent frame and the conv cache it leaves are constants of the weights:
:meth:`CogVideoXVAE.encode_history` computes them once per image size and then encodes only the 4
real frames. The authors encode the 8 frames as one chunk, where GroupNorm statistics also span
the zero frames, which makes the zero part input-dependent and uncachable; the two differ only in
those GroupNorm statistics. The chunked definition is the default everywhere (training caches,
planner, world model) so the cached path is exact; ``history_single_chunk`` (the ``paper`` preset)
switches to the authors' one-chunk encode (:meth:`CogVideoXVAE.encode_history_single_chunk`).

Latents are the posterior mean times ``scaling_factor`` (the authors cache one ``sample()``;
``sample=True`` with a generator gives that for training). Layout is (B, F, 16, h, w).
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers import AutoencoderKLCogVideoX
from torch import nn

from model.presets import LATENT_CHANNELS, NUM_PADDING_FRAMES, TEMPORAL_COMPRESSION, WorldDriveConfig
from model.types import NUM_HISTORY_FRAMES

HISTORY_CHUNK_FRAMES = NUM_PADDING_FRAMES  # frames per causal encoder chunk
# Largest frame (H x W pixels) whose batch-1 fp32 CPU encode runs as a batch of two identical rows
# (see CogVideoXVAE.encode_history): the cpu preset's 64x128 with room to spare. Above it a second
# row would double the encoder's activations (GBs at the paper's 512x1024) for a speed-up that was
# only measured at small sizes.
DUPLICATE_MAX_PIXELS = 128 * 256


def frames_to_tensor(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 video frames (B, T, H, W, 3) -> the VAE's float32 input (B, T, 3, H, W) in [-1, 1].

    x * (2 / 255) - 1, the same mapping as ``WorldDrive.prepare_frames`` (without its resize), for
    frames already at the VAE's size (the training caches, rendered futures).
    """
    tensor = frames if isinstance(frames, torch.Tensor) else torch.from_numpy(np.array(frames))
    return tensor.permute(0, 1, 4, 2, 3).float() * (2.0 / 255.0) - 1.0


def build_cogvideox_vae(config: WorldDriveConfig) -> AutoencoderKLCogVideoX:
    """A randomly initialised ``AutoencoderKLCogVideoX`` with the preset's shape."""
    blocks = len(config.vae_block_out_channels)
    return AutoencoderKLCogVideoX(
        in_channels=3,
        out_channels=3,
        down_block_types=("CogVideoXDownBlock3D",) * blocks,
        up_block_types=("CogVideoXUpBlock3D",) * blocks,
        block_out_channels=config.vae_block_out_channels,
        latent_channels=LATENT_CHANNELS,
        layers_per_block=config.vae_layers_per_block,
        norm_num_groups=config.vae_norm_num_groups,
        temporal_compression_ratio=TEMPORAL_COMPRESSION,
        scaling_factor=config.vae_scaling_factor,
        sample_height=config.world_model_image_size[0],
        sample_width=config.world_model_image_size[1],
    )


def _map_cache(cache: Any, fn: Callable[[torch.Tensor], torch.Tensor]) -> Any:
    if isinstance(cache, dict):
        return {key: _map_cache(value, fn) for key, value in cache.items()}
    if isinstance(cache, torch.Tensor):
        return fn(cache)
    return cache


class CogVideoXVAE(nn.Module):
    """History/future encoding and decoding around a diffusers CogVideoX VAE."""

    def __init__(
        self, vae: AutoencoderKLCogVideoX, autocast_bf16: bool = False, decode_bf16: bool = False
    ) -> None:
        super().__init__()
        self.vae = vae
        # Runtime knobs, not architecture: bf16 autocast for encoding and for decoding.
        self.autocast_bf16 = autocast_bf16
        self.decode_bf16 = decode_bf16
        # Architecture (``history_single_chunk`` of the config, set by WorldDrive): the history clip as
        # one 8-frame chunk, as the authors encode it.
        self.single_chunk_history = False
        self._padding_cache: dict[tuple, tuple[torch.Tensor, dict]] = {}

    @property
    def scaling_factor(self) -> float:
        return float(self.vae.config.scaling_factor)

    def train(self, mode: bool = True) -> CogVideoXVAE:
        self._padding_cache.clear()  # weights may change while training
        return super().train(mode)

    def clear_padding_cache(self) -> None:
        """Forget the cached zero-chunk encoding (call after changing the VAE weights in eval mode)."""
        self._padding_cache.clear()

    def _autocast(self, device: torch.device, enabled: bool | None = None) -> AbstractContextManager:
        enabled = self.autocast_bf16 if enabled is None else enabled
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)

    def _to_latents(
        self, moments: torch.Tensor, sample: bool, generator: torch.Generator | None
    ) -> torch.Tensor:
        # moments (B, 32, F, h, w): posterior mean and log-variance -> (B, F, 16, h, w) scaled latents
        mean, logvar = moments.float().chunk(2, dim=1)
        if sample:
            std = torch.exp(0.5 * logvar.clamp(-30.0, 20.0))
            noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            mean = mean + std * noise
        return (mean * self.scaling_factor).permute(0, 2, 1, 3, 4).contiguous()

    def _padding_state(self, frames: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Encoder output and conv cache of the all-zero first chunk, for batch 1 (cached in eval)."""
        _, _, channels, height, width = frames.shape
        # int(): under torch.jit.trace sizes are traced values, and the cache must still hit.
        key = (int(height), int(width), frames.device, frames.dtype, self.autocast_bf16)
        state = self._padding_cache.get(key)
        if state is None:
            zeros = frames.new_zeros(1, channels, HISTORY_CHUNK_FRAMES, height, width)
            with torch.no_grad(), self._autocast(frames.device):
                moments, conv_cache = self.vae.encoder(zeros)
            # Cloned: a compiled (CUDA-graph) encoder reuses its output buffers on the next call.
            state = (moments.clone(), _map_cache(conv_cache, torch.clone))
            if not self.training:
                self._padding_cache[key] = state
        return state

    def encode_history(
        self, frames: torch.Tensor, sample: bool = False, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """frames (B, 4, 3, H, W) in [-1, 1], oldest first -> history latents (B, 2, 16, H/8, W/8).

        Zero-padding chunk from the cache, then the 4 real frames through the encoder with its
        conv cache: equal to :meth:`encode_history_reference` (tested).
        """
        batch, num_frames = frames.shape[:2]
        if num_frames != NUM_HISTORY_FRAMES:
            raise ValueError(f"expected {NUM_HISTORY_FRAMES} history frames, got {num_frames}")
        if self.single_chunk_history:
            return self.encode_history_single_chunk(frames, sample, generator)
        small = frames.shape[-2] * frames.shape[-1] <= DUPLICATE_MAX_PIXELS
        if batch == 1 and small and not sample and frames.device.type == "cpu" and not self.autocast_bf16:
            # oneDNN's fp32 Conv3d takes a slower path at batch 1 than at batch 2 on CPU, so a single
            # small row is encoded as two identical rows and the first is kept. Same values. Only for
            # small frames (DUPLICATE_MAX_PIXELS): the second row doubles the activation memory.
            return self.encode_history(frames.expand(2, -1, -1, -1, -1), sample, generator)[:1]
        padding_moments, padding_cache = self._padding_state(frames)
        cache = _map_cache(padding_cache, lambda t: t.expand(batch, *t.shape[1:]))
        clip = frames.transpose(1, 2)  # (B, 3, 4, H, W)
        with self._autocast(frames.device):
            real_moments, _ = self.vae.encoder(clip, conv_cache=cache)
        moments = torch.cat(
            [padding_moments.float().expand(batch, -1, -1, -1, -1), real_moments.float()], dim=2
        )
        return self._to_latents(moments, sample, generator)

    def encode_history_single_chunk(
        self, frames: torch.Tensor, sample: bool = False, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The authors' history encode: ``vae.encode`` of the clip [4 zero frames; 4 frames] as one 8-frame
        chunk (``TrajWorldFeatureBuilder._get_camera_feature`` in
        ``navsim/agents/worlddrive/worlddrive_features.py``; diffusers' default frame batch is 8). The
        GroupNorm statistics span the zero frames, so nothing is cached."""
        clip = torch.cat([torch.zeros_like(frames), frames], dim=1).transpose(1, 2)
        previous = self.vae.num_sample_frames_batch_size
        self.vae.num_sample_frames_batch_size = clip.shape[2]
        try:
            with self._autocast(frames.device):
                moments = self.vae._encode(clip)
        finally:
            self.vae.num_sample_frames_batch_size = previous
        return self._to_latents(moments, sample, generator)

    def encode_history_reference(self, frames: torch.Tensor) -> torch.Tensor:
        """The uncached definition: ``vae.encode`` of [4 zero frames; 4 frames] in 4-frame chunks."""
        clip = torch.cat([torch.zeros_like(frames), frames], dim=1).transpose(1, 2)
        previous = self.vae.num_sample_frames_batch_size
        self.vae.num_sample_frames_batch_size = HISTORY_CHUNK_FRAMES
        try:
            with self._autocast(frames.device):
                moments = self.vae._encode(clip)
        finally:
            self.vae.num_sample_frames_batch_size = previous
        return self._to_latents(moments, sample=False, generator=None)

    def encode_video(
        self, frames: torch.Tensor, sample: bool = False, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """frames (B, T, 3, H, W) in [-1, 1] -> latents (B, 1 + (T-1)//4, 16, H/8, W/8) (e.g. 9 -> 3)."""
        with self._autocast(frames.device):
            moments = self.vae._encode(frames.transpose(1, 2))
        return self._to_latents(moments, sample, generator)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """latents (B, F, 16, h, w) scaled -> frames (B, T, 3, 8h, 8w) in [-1, 1] (3 latents -> 9 frames)."""
        z = (latents.float() / self.scaling_factor).transpose(1, 2)
        with self._autocast(latents.device, self.decode_bf16):
            video = self.vae.decode(z).sample
        return video.float().clamp(-1.0, 1.0).transpose(1, 2)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.encode_history(frames)


def load_pretrained_vae(path: str | Path) -> AutoencoderKLCogVideoX:
    """CogVideoX VAE weights from a local diffusers-layout directory (``<path>/vae``); never a hub."""
    root = Path(path)
    if not (root / "vae" / "config.json").is_file():
        raise FileNotFoundError(
            f"no CogVideoX VAE at {root / 'vae'}: expected a local CogVideoX-2B directory in diffusers "
            "layout "
            "(vae/, transformer/, scheduler/); nothing is downloaded"
        )
    return AutoencoderKLCogVideoX.from_pretrained(str(root), subfolder="vae", local_files_only=True)
