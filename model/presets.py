"""The single source of truth for model shapes: the ``paper`` and ``cpu`` presets.

A :class:`WorldDriveConfig` is the architecture (it is what ``config.json`` stores); runtime knobs
(device, bf16 autocast, compile) are not part of it. ``paper`` follows the authors' released code
(``navsim/agents/worlddrive/`` and ``ta_dwm/config/ta_dwm_navsim.py``): CogVideoX-2B VAE and
30-layer 1920-wide DiT, 512x1024 planner input,
256x512 world-model input, d=512 8-layer planner decoder, 256 anchors, M=2048, K=5. ``cpu`` keeps
every stage and shrinks widths and image sizes, so that the service can plan in real time on a CPU
(its latency budget and the measurements are in the documentation). ``paper-mini`` is a test
configuration: the paper's topology (planner image size twice the world model's, an 8-layer planner
decoder, 4-layer rewarder decoders, the paper's VAE block count) at tiny widths, so that the paper's
training path (two caches at two image sizes, its schedules, bf16 autocast, activation checkpointing,
sharded data parallel) runs in the test suite on a CPU. The paper's 3D RoPE and its second world model
are architecture parity work that this configuration does not carry yet.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from model.types import NUM_FUTURE_FRAMES, NUM_HISTORY_FRAMES

# ``paper-mini``: the paper's topology at tiny widths for the training tests; ``paper-tiny``: the same
# at the widths the authors'-code parity fixtures are written at.
PRESET_NAMES = ("paper", "cpu", "paper-mini", "paper-tiny")
CANDIDATE_ENCODERS = ("planner", "simulation")
LATENT_CHANNELS = 16  # CogVideoX latent width, both presets
SPATIAL_COMPRESSION = 8
TEMPORAL_COMPRESSION = 4
PATCH_SIZE = 2
# Latent frames: history clip (4 zero + 4 real frames) -> 2; 9 future frames -> 3.
HISTORY_LATENT_FRAMES = 2
FUTURE_LATENT_FRAMES = (NUM_FUTURE_FRAMES - 1) // TEMPORAL_COMPRESSION + 1
NUM_PADDING_FRAMES = NUM_HISTORY_FRAMES

# The CogVideoX-2B scheduler (public scheduler_config.json); class defaults differ, so always pass it.
COGVIDEOX_SCHEDULER: dict[str, Any] = {
    "num_train_timesteps": 1000,
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "clip_sample": False,
    "set_alpha_to_one": True,
    "steps_offset": 0,
    "prediction_type": "v_prediction",
    "rescale_betas_zero_snr": True,
    "snr_shift_scale": 3.0,
    "timestep_spacing": "trailing",
}


@dataclass(frozen=True)
class DecoderConfig:
    """A post-norm transformer decoder (SDPA): layers, heads, FFN width, dropout."""

    layers: int
    heads: int
    ffn: int
    dropout: float


@dataclass(frozen=True)
class WorldDriveConfig:
    """Every architecture number of WorldDrive. Image sizes are (H, W) in pixels."""

    preset: str
    planner_image_size: tuple[int, int]
    world_model_image_size: tuple[int, int]
    # CogVideoX VAE (diffusers AutoencoderKLCogVideoX kwargs beyond the fixed 3 -> 16 channels).
    vae_block_out_channels: tuple[int, ...]
    vae_layers_per_block: int
    vae_norm_num_groups: int
    vae_scaling_factor: float
    # Visual adapter (1x1 conv Mlp on 2 x 16 history-latent channels).
    adapter_hidden: int
    # Trajectory vocabulary and encoder.
    num_anchors: int
    topk: int  # K trajectory tokens / rewarder candidates
    trajectory_hidden: int
    trajectory_dim: int
    # TA-DiT (diffusers CogVideoXTransformer3DModel).
    dit_layers: int
    dit_heads: int
    dit_head_dim: int
    dit_time_embed_dim: int
    # Planner.
    planner_dim: int
    planner_decoder: DecoderConfig
    # Rewarder.
    scene_decoder: DecoderConfig
    trajectory_decoder: DecoderConfig
    # Runtime defaults that callers read (not architecture, but preset-specific).
    default_simulation_steps: int = 50
    max_plan_batch: int = 8
    # TA-DiT: also add the mean trajectory token to the timestep embedding (diffusers'
    # ``TimestepEmbedding(cond_proj_dim=...)``), so the trajectory modulates every block's adaLN as
    # well as joining attention. Not in the paper (its trajectory enters as tokens only): off for
    # ``paper``, on for ``cpu``; a checkpoint's config.json decides (older ones lack the key: off).
    dit_trajectory_adaln: bool = False
    scheduler: dict[str, Any] = field(default_factory=lambda: dict(COGVIDEOX_SCHEDULER))
    # Score-head hidden widths (Linear d -> hidden -> out). The authors derive them from d
    # (``worlddrive_planner.py``: imitation d/8, offset d/4, simulation 128; ``worlddrive_refiner.py``:
    # reward d/4); these defaults are the cpu preset's.
    imitation_head_hidden: int = 64
    offset_head_hidden: int = 128
    sim_head_hidden: int = 128
    reward_head_hidden: int = 128
    # Parity with the authors' code (docs/model.md, "Parity with the authors' code"); every switch
    # defaults to the cpu preset's behaviour, so checkpoints whose config lacks a key load as before.
    # The authors' sin-cos layouts: diffusers ``get_3d_sincos_pos_embed`` over the planner's visual
    # tokens, ``get_2d_sincos_pos_embed`` (base-size rescaled) over the rewarder's queries.
    authors_positions: bool = False
    # The planner's visual projector with timm ``Mlp`` dropout placement (after GELU and after fc2).
    projector_dropout_timm: bool = False
    # 3D RoPE (``image_rotary_emb``) in every TA-DiT block, beside the sin-cos absolute positions.
    dit_rotary: bool = False
    # The history clip [4 zeros; 4 frames] VAE-encoded as one 8-frame chunk (the authors) instead of two
    # 4-frame causal chunks with a cached zero chunk.
    history_single_chunk: bool = False
    # A second TA-DiT (with its own adapter and trajectory encoder) at world_model_image_size for
    # /simulate and the rewarder's targets; the first one is then the planner-size representation model.
    simulation_world_model: bool = False
    # Whose trajectory encoder embeds the rewarder's candidates: the planner's copy, or the simulation
    # world model's (the authors' evaluation, ``trajencoder_wm`` in ``worlddrive_agent.py``).
    rewarder_candidate_encoder: str = "planner"
    # How a trajectory picks the K anchors of its world-model tokens (model.vocabulary.nearest_anchors):
    # "l2" (the 24-d distance used everywhere else) or "xy_path" (the authors' agent at inference).
    token_anchor_metric: str = "l2"

    def __post_init__(self) -> None:
        if self.preset not in PRESET_NAMES:
            raise ValueError(f"preset must be one of {list(PRESET_NAMES)}, got {self.preset!r}")
        for name in ("planner_image_size", "world_model_image_size"):
            size = tuple(getattr(self, name))
            object.__setattr__(self, name, size)
            unit = SPATIAL_COMPRESSION * PATCH_SIZE
            if len(size) != 2 or size[0] % unit or size[1] % unit:
                raise ValueError(f"{name} must be (H, W) with both multiples of {unit}, got {size}")
        object.__setattr__(self, "vae_block_out_channels", tuple(self.vae_block_out_channels))
        if any(c % self.vae_norm_num_groups for c in self.vae_block_out_channels):
            raise ValueError("vae_norm_num_groups must divide every vae_block_out_channels entry")
        if self.trajectory_dim != self.planner_dim:
            raise ValueError("trajectory_dim must equal planner_dim (candidate tokens feed the rewarder)")
        if not 1 <= self.topk <= 16:
            raise ValueError("topk must be within 1..16")
        if self.token_anchor_metric not in ("l2", "xy_path"):
            raise ValueError("token_anchor_metric must be 'l2' or 'xy_path'")
        if self.rewarder_candidate_encoder not in CANDIDATE_ENCODERS:
            raise ValueError(f"rewarder_candidate_encoder must be one of {list(CANDIDATE_ENCODERS)}")
        if self.rewarder_candidate_encoder == "simulation" and not self.simulation_world_model:
            raise ValueError("rewarder_candidate_encoder 'simulation' needs simulation_world_model")

    # Derived sizes, defined once here.
    @property
    def dit_width(self) -> int:
        return self.dit_heads * self.dit_head_dim

    @property
    def planner_latent_size(self) -> tuple[int, int]:
        return (
            self.planner_image_size[0] // SPATIAL_COMPRESSION,
            self.planner_image_size[1] // SPATIAL_COMPRESSION,
        )

    @property
    def world_model_latent_size(self) -> tuple[int, int]:
        h, w = self.world_model_image_size
        return (h // SPATIAL_COMPRESSION, w // SPATIAL_COMPRESSION)

    @property
    def num_visual_tokens(self) -> int:
        h, w = self.planner_latent_size
        return (h // PATCH_SIZE) * (w // PATCH_SIZE)

    @property
    def num_future_queries(self) -> int:
        """M: one future-scene query per world-model latent pixel (2048 = 32 x 64 in the paper)."""
        h, w = self.world_model_latent_size
        return h * w

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldDriveConfig:
        """Build from ``to_dict`` output; unknown keys are an error (they would be silently ignored)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown WorldDrive config keys {unknown}; known keys: {sorted(known)}")
        values = dict(data)
        for name in ("planner_decoder", "scene_decoder", "trajectory_decoder"):
            if isinstance(values.get(name), dict):
                values[name] = DecoderConfig(**values[name])
        for name in ("planner_image_size", "world_model_image_size", "vae_block_out_channels"):
            if name in values:
                values[name] = tuple(values[name])
        return cls(**values)


def paper_config() -> WorldDriveConfig:
    """The authors' shapes (their ``navsim/agents/worlddrive/`` and ``ta_dwm/config/ta_dwm_navsim.py``)."""
    return WorldDriveConfig(
        preset="paper",
        planner_image_size=(512, 1024),
        world_model_image_size=(256, 512),
        vae_block_out_channels=(128, 256, 256, 512),
        vae_layers_per_block=3,
        vae_norm_num_groups=32,
        vae_scaling_factor=1.15258426,
        adapter_hidden=64,
        num_anchors=256,
        topk=5,
        trajectory_hidden=1024,
        trajectory_dim=512,
        dit_layers=30,
        dit_heads=30,
        dit_head_dim=64,
        dit_time_embed_dim=512,
        planner_dim=512,
        planner_decoder=DecoderConfig(layers=8, heads=8, ffn=1024, dropout=0.3),
        scene_decoder=DecoderConfig(layers=4, heads=8, ffn=1024, dropout=0.3),
        trajectory_decoder=DecoderConfig(layers=4, heads=8, ffn=1024, dropout=0.0),
        default_simulation_steps=50,
        max_plan_batch=8,
        imitation_head_hidden=64,
        offset_head_hidden=128,
        sim_head_hidden=128,
        reward_head_hidden=128,
        authors_positions=True,
        projector_dropout_timm=True,
        dit_rotary=True,
        history_single_chunk=True,
        simulation_world_model=True,
        rewarder_candidate_encoder="simulation",
        token_anchor_metric="xy_path",
    )


def cpu_config() -> WorldDriveConfig:
    """Every stage of the paper, narrowed so that planning fits the service's CPU latency budget."""
    return WorldDriveConfig(
        preset="cpu",
        planner_image_size=(64, 128),
        world_model_image_size=(64, 128),
        # The full-resolution stage dominates the encode's cost, so it gets the fewest channels.
        vae_block_out_channels=(4, 8, 16, 16),
        vae_layers_per_block=1,
        vae_norm_num_groups=4,
        vae_scaling_factor=1.0,
        adapter_hidden=64,
        num_anchors=256,
        topk=5,
        trajectory_hidden=256,
        trajectory_dim=128,
        dit_layers=4,
        dit_heads=4,
        dit_head_dim=32,
        dit_time_embed_dim=128,
        planner_dim=128,
        planner_decoder=DecoderConfig(layers=2, heads=4, ffn=256, dropout=0.1),
        scene_decoder=DecoderConfig(layers=1, heads=4, ffn=256, dropout=0.1),
        trajectory_decoder=DecoderConfig(layers=1, heads=4, ffn=256, dropout=0.0),
        default_simulation_steps=10,
        max_plan_batch=8,
        dit_trajectory_adaln=True,
    )


def paper_mini_config() -> WorldDriveConfig:
    """The paper's topology at tiny widths (a test configuration, seconds per training phase on a CPU).

    ``paper`` with every authors'-parity switch (3D RoPE, the simulation TA-DiT beside the
    representation one, the single-chunk history encode, their position layouts): the planner sees
    twice the world model's image size (64x128 against 32x64, so the planner gets 8x16 latents and the
    rewarder's M = 4 x 8 future queries), an 8-layer planner decoder and 4-layer rewarder decoders, a
    4-block VAE, K = 5, 256 anchors. Widths are the smallest that keep every stage.
    """
    return _paper_at_test_widths(
        preset="paper-mini",
        vae_block_out_channels=(4, 8, 8, 8),
        vae_scaling_factor=1.0,
        adapter_hidden=16,
        num_anchors=256,
        topk=5,
        planner_decoder=DecoderConfig(layers=8, heads=2, ffn=64, dropout=0.3),
        scene_decoder=DecoderConfig(layers=4, heads=2, ffn=64, dropout=0.3),
        trajectory_decoder=DecoderConfig(layers=4, heads=2, ffn=64, dropout=0.0),
        sim_head_hidden=8,
        default_simulation_steps=4,
        max_plan_batch=4,
    )


def paper_tiny_config() -> WorldDriveConfig:
    """The paper's topology and every authors'-parity switch at test widths: the shapes at which
    ``tools/parity/make_authors_fixtures.py`` runs the authors' code (the widths their code derives
    from d follow it: head hiddens d/8 and d/4, trajectory hidden 2d, rewarder FFN 2d)."""
    return _paper_at_test_widths(
        preset="paper-tiny",
        vae_block_out_channels=(4, 4, 8, 8),
        num_anchors=16,
        planner_decoder=DecoderConfig(layers=2, heads=4, ffn=64, dropout=0.3),
        scene_decoder=DecoderConfig(layers=4, heads=8, ffn=64, dropout=0.3),
        trajectory_decoder=DecoderConfig(layers=4, heads=8, ffn=64, dropout=0.0),
        default_simulation_steps=2,
    )


def _paper_at_test_widths(**changes) -> WorldDriveConfig:
    """``paper`` with every parity switch at the widths both test presets share (64x128 planner and
    32x64 world-model images, a one-layer-per-block VAE, 2-block 2-head DiTs, d = 32), then
    ``changes``."""
    shared = dict(
        planner_image_size=(64, 128),
        world_model_image_size=(32, 64),
        vae_layers_per_block=1,
        vae_norm_num_groups=4,
        trajectory_hidden=64,
        trajectory_dim=32,
        dit_layers=2,
        dit_heads=2,
        dit_head_dim=16,
        dit_time_embed_dim=32,
        planner_dim=32,
        imitation_head_hidden=4,
        offset_head_hidden=8,
        reward_head_hidden=8,
    )
    return dataclasses.replace(paper_config(), **{**shared, **changes})


def get_config(preset: str) -> WorldDriveConfig:
    """The config of a named preset."""
    if preset == "paper":
        return paper_config()
    if preset == "cpu":
        return cpu_config()
    if preset == "paper-mini":
        return paper_mini_config()
    if preset == "paper-tiny":
        return paper_tiny_config()
    raise ValueError(f"unknown preset {preset!r}; expected one of {list(PRESET_NAMES)}")
