"""Phase 1: TA-DWM, the trajectory-aware world model (paper Sec. 3.4, L_world).

Trains the visual adapter, the world model's trajectory encoder and the TA-DiT together with
:func:`model.world_model.world_model_loss`: history latents (through the adapter) and trajectory
tokens condition the diffusion of the future latents. Each row is the expert trajectory with its
logged future, or (with probability ``counterfactual_fraction``) the sample's counterfactual
trajectory with the renderer's true future along it, so the model must follow the trajectory
rather than memorise the log.

With ``train_adapter=False`` (``worlddrive train world-model --keep-planner``) the adapter stays
frozen and only the trajectory encoder and the TA-DiT learn: the planner and the rewarder of the
init checkpoint read the adapter, so they stay valid, and the phase leaves their weights alone.

``activation_checkpointing`` (on for the ``paper`` presets): the DiT blocks' activations are
recomputed in the backward pass instead of kept (diffusers' ``enable_gradient_checkpointing``), so
a 30-layer 1920-wide DiT at 256x512 trains in a GPU's memory; :meth:`WorldModelObjective.release`
switches it off again after training.
"""

from __future__ import annotations

import numpy as np
import torch

from model.training.frame_cache import FrameCache
from model.training.latent_cache import LatentCache
from model.training.trainer import Objective
from model.world_model import world_model_loss
from model.worlddrive import WorldDrive


class WorldModelObjective(Objective):
    """L_world over cached latents (rows with future latents only)."""

    def __init__(
        self,
        model: WorldDrive,
        latents: LatentCache,
        frames: FrameCache,
        counterfactual_fraction: float = 0.5,
        seed: int = 0,
        train_adapter: bool = True,
        activation_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        self.adapter = model.adapter
        self.train_adapter = train_adapter
        self.adapter.requires_grad_(train_adapter)
        self.trajectory_encoder = model.trajectory_encoder
        self.world_model = model.world_model
        self.register_buffer("anchors", model.anchors.detach().clone(), persistent=False)
        self.topk = model.config.topk
        self.token_metric = model.config.token_anchor_metric
        self.latents = latents
        self.frames = frames
        self.counterfactual_fraction = counterfactual_fraction
        self.seed = seed
        self.dataset_size = latents.future_count
        if activation_checkpointing:
            self.world_model.transformer.enable_gradient_checkpointing()

    def release(self) -> None:
        """Back to plain inference after training (activation checkpointing off)."""
        transformer = self.world_model.transformer
        if transformer.gradient_checkpointing:
            transformer.disable_gradient_checkpointing()

    def on_train_start(self) -> None:
        if not self.train_adapter:
            self.adapter.eval()

    def make_batch(self, indices: np.ndarray, step: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, step])
        counterfactual = rng.random(len(indices)) < self.counterfactual_fraction
        futures, trajectories = [], []
        for index, use_cf in zip(indices, counterfactual, strict=True):
            source = (
                (self.latents.cf_future, self.frames.cf_trajectory)
                if use_cf
                else (
                    self.latents.future,
                    self.frames.expert,
                )
            )
            futures.append(source[0][index])
            trajectories.append(source[1][index])
        return {
            "history": torch.from_numpy(np.stack([self.latents.history[i] for i in indices])),
            "future": torch.from_numpy(np.stack(futures)),
            "trajectory": torch.from_numpy(np.stack(trajectories)),
        }

    def forward(self, batch, generator):
        history = batch["history"].float()
        adapted = self.adapter(history)
        tokens = self.trajectory_encoder(
            batch["trajectory"].float(), self.anchors, self.topk, self.token_metric
        )
        loss = world_model_loss(
            self.world_model, history, batch["future"].float(), adapted, tokens, generator=generator
        )
        return loss, {}
