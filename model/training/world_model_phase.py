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

Two world models (``simulation_world_model``, the ``paper`` presets): ``parts="simulation"``
trains the simulation model (``model.simulation``: its own adapter, trajectory encoder and TA-DiT)
on the world-size latents, ``parts="representation"`` the planner-size one the planner inherits
from (``model.adapter``, ``model.trajectory_encoder``, ``model.world_model``) on planner-size
latents; the trajectories always come from the world-size frame cache (same rows).
:func:`init_representation` starts the second from the first (see the curriculum).

``activation_checkpointing`` (on for the ``paper`` presets): the DiT blocks' activations are
recomputed in the backward pass instead of kept (diffusers' ``enable_gradient_checkpointing``), so
a 30-layer 1920-wide DiT at 256x512 trains in a GPU's memory; :meth:`WorldModelObjective.release`
switches it off again after training.
"""

from __future__ import annotations

import numpy as np
import torch

from model.adapter import VisualAdapter
from model.training.frame_cache import FrameCache
from model.training.latent_cache import LatentCache
from model.training.trainer import Objective
from model.trajectory_encoder import TrajectoryEncoder
from model.world_model import TrajectoryAwareDiT, world_model_loss
from model.worlddrive import WorldDrive

PARTS = ("representation", "simulation")


def world_model_parts(
    model: WorldDrive, parts: str
) -> tuple[VisualAdapter, TrajectoryEncoder, TrajectoryAwareDiT, str]:
    """(adapter, trajectory encoder, TA-DiT, state-dict prefix in ``model``) of ``parts``:
    "representation" (the planner's side; the only world model without ``simulation_world_model``)
    or "simulation"."""
    if parts not in PARTS:
        raise ValueError(f"parts must be one of {list(PARTS)}, got {parts!r}")
    if parts == "simulation":
        if model.simulation is None:
            raise ValueError("parts='simulation' needs a config with simulation_world_model")
        sim = model.simulation
        return sim.adapter, sim.trajectory_encoder, sim.world_model, "simulation."
    return model.adapter, model.trajectory_encoder, model.world_model, ""


@torch.no_grad()
def init_representation(model: WorldDrive) -> None:
    """Copy the simulation model's adapter, trajectory encoder and TA-DiT into the representation
    model (same shapes: the DiT's positions, RoPE or sin-cos, are computed per image size, not
    stored), the start of its planner-size fine-tune."""
    if model.simulation is None:
        raise ValueError("init_representation needs a config with simulation_world_model")
    model.adapter.load_state_dict(model.simulation.adapter.state_dict())
    model.trajectory_encoder.load_state_dict(model.simulation.trajectory_encoder.state_dict())
    model.world_model.load_state_dict(model.simulation.world_model.state_dict())


class WorldModelObjective(Objective):
    """L_world over cached latents (rows with future latents only) for one world model's parts.

    ``latents``: history and future latents at that model's size; ``frames``: the world-size frame
    cache (its trajectories). ``state_prefix``: where the objective's state dict sits in the model's.
    """

    def __init__(
        self,
        model: WorldDrive,
        latents: LatentCache,
        frames: FrameCache,
        counterfactual_fraction: float = 0.5,
        seed: int = 0,
        train_adapter: bool = True,
        activation_checkpointing: bool = False,
        parts: str = "representation",
        train_trajectory_encoder: bool = True,
    ) -> None:
        super().__init__()
        self.adapter, self.trajectory_encoder, self.world_model, self.state_prefix = world_model_parts(
            model, parts
        )
        self.train_adapter = train_adapter
        self.adapter.requires_grad_(train_adapter)
        self.train_trajectory_encoder = train_trajectory_encoder
        if not train_trajectory_encoder:  # the rewarder of ``init`` reads it (see the curriculum)
            self.trajectory_encoder.requires_grad_(False)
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
        if not self.train_trajectory_encoder:
            self.trajectory_encoder.eval()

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
