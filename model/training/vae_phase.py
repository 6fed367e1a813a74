"""Phase 0 (``cpu`` preset only): fit the small causal CogVideoX VAE on procedural frames, then freeze.

The ``paper`` preset uses CogVideoX-2B's pretrained VAE frozen (the paper's 'VAE pretrain'); the
``cpu`` preset's narrow VAE has no pretrained weights, so it is trained here first. Data: 9-frame
clips at 0.5 s spacing cut from the 13-frame timeline [history; future] of the cache (expert or
counterfactual future, so the VAE sees the views every trajectory leads to). A full 9-frame clip at
the deployed size makes every step expensive on a CPU, so ``crop`` (a random 8-pixel-aligned
window; the VAE is fully convolutional) trades fidelity to the deployed shape for more steps in the
same time. (Clips
stay 9 frames: CogVideoX decodes 3 latent frames to 9 but 2 to 8, so shorter clips do not
round-trip.) Loss: L1 + MSE reconstruction of the clip through the posterior sample, plus
``kl_weight`` x KL(q || N(0, I)).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from model.training.frame_cache import FrameCache
from model.training.trainer import Objective
from model.types import NUM_FUTURE_FRAMES, NUM_HISTORY_FRAMES
from model.vae import CogVideoXVAE, frames_to_tensor

CLIP_FRAMES = NUM_FUTURE_FRAMES  # 9 frames -> 3 latent frames, as the world model's futures
TIMELINE_FRAMES = NUM_HISTORY_FRAMES + NUM_FUTURE_FRAMES
CROP_ALIGN = 8


class VAEObjective(Objective):
    """Reconstruction + KL of 9-frame clips through the diffusers VAE."""

    def __init__(
        self,
        vae: CogVideoXVAE,
        cache: FrameCache,
        kl_weight: float = 1e-3,
        seed: int = 0,
        crop: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        if crop is not None and (crop[0] % CROP_ALIGN or crop[1] % CROP_ALIGN):
            raise ValueError(f"crop must be multiples of {CROP_ALIGN} pixels, got {crop}")
        self.crop = crop
        self.vae = vae
        self.cache = cache
        self.kl_weight = kl_weight
        self.seed = seed
        self.dataset_size = len(cache)

    def make_batch(self, indices: np.ndarray, step: int) -> dict[str, torch.Tensor]:
        clips = []
        for index in indices:
            rng = np.random.default_rng([self.seed, int(index), step])
            future = self.cache.cf_future if rng.random() < 0.5 else self.cache.future
            timeline = np.concatenate([self.cache.history[index], future[index]])
            start = int(rng.integers(0, TIMELINE_FRAMES - CLIP_FRAMES + 1))
            clip = timeline[start : start + CLIP_FRAMES]
            if self.crop is not None:
                height, width = clip.shape[1:3]
                top = CROP_ALIGN * int(rng.integers(0, (height - self.crop[0]) // CROP_ALIGN + 1))
                left = CROP_ALIGN * int(rng.integers(0, (width - self.crop[1]) // CROP_ALIGN + 1))
                clip = clip[:, top : top + self.crop[0], left : left + self.crop[1]]
            clips.append(clip)
        return {"clip": torch.from_numpy(np.stack(clips))}

    def forward(self, batch, generator):
        video = frames_to_tensor(batch["clip"]).transpose(1, 2)  # (B, 3, T, H, W)
        moments = self.vae.vae._encode(video)
        mean, logvar = moments.float().chunk(2, dim=1)
        logvar = logvar.clamp(-30.0, 20.0)
        noise = torch.randn(mean.shape, generator=generator).to(mean.device)
        latents = mean + torch.exp(0.5 * logvar) * noise
        reconstruction = self.vae.vae.decode(latents).sample
        l1 = F.l1_loss(reconstruction, video)
        mse = F.mse_loss(reconstruction, video)
        kl = 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).mean()
        loss = l1 + mse + self.kl_weight * kl
        psnr = 10.0 * torch.log10(4.0 / mse.detach().clamp_min(1e-10))  # signal range [-1, 1]
        return loss, {"l1": l1, "mse": mse, "kl": kl, "psnr": psnr}
