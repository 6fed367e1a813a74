"""TA-DiT, the trajectory-aware driving world model (paper Sec. 3.1).

diffusers' ``CogVideoXTransformer3DModel`` with the K trajectory tokens in place of T5 text tokens
(``encoder_hidden_states``, ``text_embed_dim`` = trajectory width, ``max_text_seq_length`` = K;
they join the video tokens in full self-attention) and CogVideoX-I2V style conditioning: the
adapted clean history latents, zero-padded in time to 5 frames, are concatenated on channels with
the noisy 5-frame latents (``in_channels`` 32). v-prediction with CogVideoX's DPM or DDIM
scheduler (zero terminal SNR, trailing spacing); the 3 output frames after the 2 history frames are
the future latents (0.5 .. 4.5 s). The authors' ``ta_dwm/models/cogvideox.py`` and
``navsim/agents/worlddrive/worlddrive_generator.py`` build the same; their ``cond_proj`` is diffusers'
``text_proj``, and they also pass CogVideoX's 3D RoPE to every block beside the sin-cos positions
(``dit_rotary``: :func:`rotary_embedding`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from diffusers import CogVideoXDDIMScheduler, CogVideoXDPMScheduler, CogVideoXTransformer3DModel
from diffusers.models.embeddings import TimestepEmbedding, get_3d_rotary_pos_embed
from torch import nn

from model.presets import (
    FUTURE_LATENT_FRAMES,
    HISTORY_LATENT_FRAMES,
    LATENT_CHANNELS,
    PATCH_SIZE,
    SPATIAL_COMPRESSION,
    TEMPORAL_COMPRESSION,
    WorldDriveConfig,
)

TOTAL_LATENT_FRAMES = HISTORY_LATENT_FRAMES + FUTURE_LATENT_FRAMES  # 5
# CogVideoX's base resolution (pixels, H x W): the RoPE grid is a crop of it.
ROTARY_BASE_SIZE = (480, 720)
SAMPLERS = ("dpm", "ddim")
TRAJECTORY_EMBEDDING_WEIGHT = "time_embedding.cond_proj.weight"


def build_transformer(config: WorldDriveConfig) -> CogVideoXTransformer3DModel:
    """A randomly initialised CogVideoX transformer with the preset's TA-DiT shape."""
    latent_h, latent_w = config.world_model_latent_size
    transformer = CogVideoXTransformer3DModel(
        num_attention_heads=config.dit_heads,
        attention_head_dim=config.dit_head_dim,
        in_channels=2 * LATENT_CHANNELS,
        out_channels=LATENT_CHANNELS,
        time_embed_dim=config.dit_time_embed_dim,
        text_embed_dim=config.trajectory_dim,
        num_layers=config.dit_layers,
        sample_width=latent_w,
        sample_height=latent_h,
        sample_frames=(TOTAL_LATENT_FRAMES - 1) * TEMPORAL_COMPRESSION + 1,
        patch_size=PATCH_SIZE,
        temporal_compression_ratio=TEMPORAL_COMPRESSION,
        max_text_seq_length=config.topk,
        use_rotary_positional_embeddings=False,
    )
    if config.dit_trajectory_adaln:
        add_trajectory_embedding(transformer, config.trajectory_dim)
    return transformer


def add_trajectory_embedding(transformer: CogVideoXTransformer3DModel, trajectory_dim: int) -> None:
    """Give the timestep embedding a trajectory input: ``emb = MLP(sinusoid(t) + W c_mean)``.

    diffusers' ``TimestepEmbedding`` with ``cond_proj_dim``; the existing timestep MLP is kept and the
    new projection W starts at zero, so the transformer computes the same function until trained.
    """
    old = transformer.time_embedding
    if old.cond_proj is not None:
        return
    new = TimestepEmbedding(
        old.linear_1.in_features,
        old.linear_2.out_features,
        transformer.config.timestep_activation_fn,
        cond_proj_dim=trajectory_dim,
    ).to(device=old.linear_1.weight.device, dtype=old.linear_1.weight.dtype)
    new.load_state_dict(old.state_dict(), strict=False)
    nn.init.zeros_(new.cond_proj.weight)
    transformer.time_embedding = new


def rotary_crop_region(
    grid: tuple[int, int], base: tuple[int, int]
) -> tuple[tuple[int, int], tuple[int, int]]:
    """The token grid's (top, left), (bottom, right) inside the base grid, resized to fit and centred
    (``get_resize_crop_region_for_grid`` of the authors' ``navsim/agents/worlddrive/blocks/embeddings.py``,
    as in diffusers' CogVideoX pipeline; Python's ``round``)."""
    height, width = grid
    base_h, base_w = base
    if height / width > base_h / base_w:
        resize_h, resize_w = base_h, int(round(base_h / height * width))
    else:
        resize_h, resize_w = int(round(base_w / width * height)), base_w
    top = int(round((base_h - resize_h) / 2.0))
    left = int(round((base_w - resize_w) / 2.0))
    return (top, left), (top + resize_h, left + resize_w)


def rotary_embedding(
    latent_size: tuple[int, int], frames: int, head_dim: int, device: torch.device | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """CogVideoX 3D RoPE (cos, sin), each (frames * h/2 * w/2, head_dim), for latents of ``latent_size``.

    diffusers' ``get_3d_rotary_pos_embed`` over the patch grid cropped from the 480x720 base, as the
    authors' ``prepare_rotary_positional_embeddings`` (``navsim/agents/worlddrive/blocks/embeddings.py``,
    called by ``TrajWorldModel.step_eval`` in ``worlddrive_generator.py`` and by
    ``ta_dwm/models/diffusion.py``).
    """
    grid = (latent_size[0] // PATCH_SIZE, latent_size[1] // PATCH_SIZE)
    unit = SPATIAL_COMPRESSION * PATCH_SIZE
    base = (ROTARY_BASE_SIZE[0] // unit, ROTARY_BASE_SIZE[1] // unit)
    cos, sin = get_3d_rotary_pos_embed(
        embed_dim=head_dim,
        crops_coords=rotary_crop_region(grid, base),
        grid_size=grid,
        temporal_size=frames,
        device=device,
    )
    return cos, sin


def make_scheduler(
    scheduler_config: dict, sampler: str = "dpm"
) -> CogVideoXDPMScheduler | CogVideoXDDIMScheduler:
    """A fresh CogVideoX scheduler (they keep per-run state) of the named kind."""
    if sampler == "dpm":
        return CogVideoXDPMScheduler(**scheduler_config)
    if sampler == "ddim":
        return CogVideoXDDIMScheduler(**scheduler_config)
    raise ValueError(f"sampler must be one of {list(SAMPLERS)}, got {sampler!r}")


def generators_for(seed: int | Sequence[int], batch: int) -> list[torch.Generator]:
    """One CPU generator per row. A sequence gives row i the seed ``seed[i]`` (so a batched call
    equals single calls with those seeds); an int ``s`` means the same seed ``s`` for every row."""
    seeds = [int(seed)] * batch if isinstance(seed, int) else [int(s) for s in seed]
    if len(seeds) != batch:
        raise ValueError(f"got {len(seeds)} seeds for a batch of {batch}")
    return [torch.Generator("cpu").manual_seed(s) for s in seeds]


class TrajectoryAwareDiT(nn.Module):
    """The CogVideoX transformer plus the sampling loop and the scheduler config."""

    def __init__(
        self, config: WorldDriveConfig, transformer: CogVideoXTransformer3DModel | None = None
    ) -> None:
        super().__init__()
        self.transformer = transformer if transformer is not None else build_transformer(config)
        self.scheduler_config = dict(config.scheduler)
        self.rotary = config.dit_rotary
        self.head_dim = config.dit_head_dim
        self._rotary_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def rotary_embedding(self, frames: int, height: int, width: int, device: torch.device) -> tuple | None:
        """The 3D RoPE for (frames, height, width) latents, or None without ``dit_rotary`` (cached)."""
        if not self.rotary:
            return None
        key = (int(frames), int(height), int(width), device)
        if key not in self._rotary_cache:
            self._rotary_cache[key] = rotary_embedding((height, width), frames, self.head_dim, device)
        return self._rotary_cache[key]

    @property
    def patch_proj(self) -> nn.Conv2d:
        """The DiT patch-embedding conv (32 -> width, k=2, s=2): the planner's visual tokenizer."""
        return self.transformer.patch_embed.proj

    @property
    def condition_proj(self) -> nn.Linear:
        """The trajectory-token projection (trajectory width -> DiT width)."""
        return self.transformer.patch_embed.text_proj

    def condition(self, adapted_history: torch.Tensor) -> torch.Tensor:
        """(B, 2, 16, h, w) -> (B, 5, 16, h, w): history latents zero-padded in time."""
        batch, _, channels, height, width = adapted_history.shape
        padding = adapted_history.new_zeros(batch, FUTURE_LATENT_FRAMES, channels, height, width)
        return torch.cat([adapted_history, padding], dim=1)

    def forward(
        self, noisy: torch.Tensor, condition: torch.Tensor, tokens: torch.Tensor, timestep: torch.Tensor
    ) -> torch.Tensor:
        """noisy, condition (B, 5, 16, h, w); tokens (B, K, D); timestep (B,) -> v (B, 5, 16, h, w)."""
        model_input = torch.cat([noisy, condition.to(noisy.dtype)], dim=2)
        tokens = tokens.to(noisy.dtype)
        pooled = tokens.mean(dim=1) if self.transformer.time_embedding.cond_proj is not None else None
        frames, height, width = noisy.shape[1], noisy.shape[3], noisy.shape[4]
        return self.transformer(
            hidden_states=model_input,
            encoder_hidden_states=tokens,
            timestep=timestep,
            timestep_cond=pooled,
            image_rotary_emb=self.rotary_embedding(frames, height, width, noisy.device),
            return_dict=False,
        )[0]

    @torch.no_grad()
    def generate(
        self,
        adapted_history: torch.Tensor,
        tokens: torch.Tensor,
        steps: int,
        seed: int | Sequence[int] = 0,
        sampler: str = "dpm",
        on_step: Callable[[int, int], None] | None = None,
        initial_latents: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Sample future latents (B, 3, 16, h, w) from adapted history (B, 2, 16, h, w) and tokens (B, K, D).

        Row i's initial noise and the DPM solver's noise come from row i's own generator, so a
        batched call equals per-row calls with the same seeds. ``on_step(i, steps)`` runs after each
        denoising step; an exception raised there aborts the loop. ``initial_latents`` (B, 5, 16, h, w)
        replaces the initial noise (e.g. to replay another implementation's draw).
        """
        if steps < 1:
            raise ValueError("steps must be at least 1")
        batch, _, channels, height, width = adapted_history.shape
        device = adapted_history.device
        generators = generators_for(seed, batch)
        scheduler = make_scheduler(self.scheduler_config, sampler)
        scheduler.set_timesteps(steps, device=device)
        timesteps = scheduler.timesteps
        shape = (TOTAL_LATENT_FRAMES, channels, height, width)
        if initial_latents is None:
            latents = torch.stack([torch.randn(shape, generator=g) for g in generators]).to(device)
        else:
            latents = initial_latents.float().to(device)
        latents = latents * scheduler.init_noise_sigma
        condition = self.condition(adapted_history.float())
        previous_x0 = None
        for index, t in enumerate(timesteps):
            model_input = scheduler.scale_model_input(latents, t)
            velocity = self(model_input, condition, tokens, t.expand(batch)).float()
            if sampler == "dpm":
                back = timesteps[index - 1] if index > 0 else None
                latents, previous_x0 = scheduler.step(
                    velocity, previous_x0, t, back, latents, generator=generators, return_dict=False
                )
            else:
                latents = scheduler.step(velocity, t, latents, eta=0.0, return_dict=False)[0]
            if on_step is not None:
                on_step(index + 1, len(timesteps))
        return latents[:, HISTORY_LATENT_FRAMES:]


def world_model_loss(
    dit: TrajectoryAwareDiT,
    history_latents: torch.Tensor,
    future_latents: torch.Tensor,
    adapted_history: torch.Tensor,
    tokens: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """L_world: v-prediction trained through its x0 estimate, future frames only.

    The paper (Sec. 3.4) writes L_world as an epsilon-prediction loss; the authors'
    ``ta_dwm/models/diffusion.py`` trains CogVideoX's v-prediction through its x0 estimate instead,
    which is what this follows.


    Notation: x0 = [history; future] latents (B, 5, 16, h, w); t ~ U{0..T-1}; z_t = add_noise(x0, e, t);
    v = DiT(z_t, cond, c, t); x0_hat = sqrt(a_t) z_t - sqrt(1 - a_t) v;
    L = mean over future frames of (x0_hat - x0)^2 / (1 - a_t). The authors' "dynamic focus"
    factor (1 / cos-sim of the first and last future latents, unclamped) is left out: it can be
    negative or unbounded.
    """
    scheduler = make_scheduler(dit.scheduler_config, "ddim")
    target = torch.cat([history_latents, future_latents], dim=1).float()
    batch = target.shape[0]
    device = target.device
    steps = scheduler.config.num_train_timesteps
    timesteps = torch.randint(0, steps, (batch,), generator=generator).to(device)
    noise = torch.randn(target.shape, generator=generator).to(device)
    noisy = scheduler.add_noise(target, noise, timesteps)
    velocity = dit(noisy, dit.condition(adapted_history), tokens, timesteps).float()
    predicted_x0 = scheduler.get_velocity(velocity, noisy, timesteps)
    alphas = scheduler.alphas_cumprod.to(device)[timesteps]
    weight = (1.0 / (1.0 - alphas)).view(batch, 1, 1, 1, 1)
    error = (predicted_x0 - target)[:, HISTORY_LATENT_FRAMES:] ** 2
    return (weight * error).mean()


def adapt_cogvideox_state_dict(
    source: dict[str, torch.Tensor], target: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Fit CogVideoX-2B transformer weights to TA-DiT, as the authors' ``ta_dwm/utils/running.py``.

    Same-named tensors whose shapes differ are zero-padded or truncated per axis (patch conv
    in-channels 16 -> 32, extra channels zero; trajectory projection 4096 -> width by truncating
    columns). The optional trajectory input of the timestep embedding (``dit_trajectory_adaln``),
    which CogVideoX lacks, starts at zero."""
    fitted = {}
    for name, value in target.items():
        if name == TRAJECTORY_EMBEDDING_WEIGHT and name not in source:
            fitted[name] = torch.zeros_like(value)
            continue
        if name not in source:
            raise KeyError(f"CogVideoX checkpoint lacks tensor {name!r}")
        weights = source[name]
        if weights.shape != value.shape:
            if weights.dim() != value.dim():
                raise ValueError(
                    f"tensor {name!r}: rank {weights.dim()} cannot fit shape {tuple(value.shape)}"
                )
            resized = torch.zeros(value.shape, dtype=weights.dtype)
            slices = tuple(slice(0, min(a, b)) for a, b in zip(weights.shape, value.shape, strict=True))
            resized[slices] = weights[slices]
            weights = resized
        fitted[name] = weights
    return fitted


def load_pretrained_transformer(path: str | Path, config: WorldDriveConfig) -> CogVideoXTransformer3DModel:
    """CogVideoX-2B transformer weights from ``<path>/transformer`` (local only), fitted to TA-DiT."""
    root = Path(path)
    if not (root / "transformer" / "config.json").is_file():
        raise FileNotFoundError(
            f"no CogVideoX transformer at {root / 'transformer'}: expected a local CogVideoX-2B directory in "
            "diffusers layout; nothing is downloaded"
        )
    source = CogVideoXTransformer3DModel.from_pretrained(
        str(root), subfolder="transformer", local_files_only=True
    )
    transformer = build_transformer(config)
    fitted = adapt_cogvideox_state_dict(source.state_dict(), transformer.state_dict())
    transformer.load_state_dict(fitted)
    return transformer


def load_pretrained_scheduler_config(path: str | Path) -> dict:
    """The scheduler settings from ``<path>/scheduler`` (local only), as CogVideoX scheduler kwargs."""
    root = Path(path)
    if not (root / "scheduler").is_dir():
        raise FileNotFoundError(f"no CogVideoX scheduler at {root / 'scheduler'}; nothing is downloaded")
    scheduler = CogVideoXDPMScheduler.from_pretrained(str(root), subfolder="scheduler", local_files_only=True)
    known = CogVideoXDPMScheduler(**{}).config.keys()
    return {
        key: value
        for key, value in dict(scheduler.config).items()
        if key in known and not key.startswith("_")
    }
