"""Phase 2: the multi-modal planner with L_plan and PDM sim-reward targets for all anchors.

``representation``:
- ``inherited`` (the paper): the planner's trajectory encoder and DiT projections are copied from
  the trained world model (``planner.inherit``) and frozen with the adapter, as in the authors' code;
- ``finetune`` (not in the paper): inherited as above, but the planner's copies of the trajectory
  encoder and DiT projections train with the planner; the shared adapter stays frozen (the world
  model reads it);
- ``scratch``: the adapter and those inherited parts are re-initialised at random and trained with
  the planner. With a VAE-phase checkpoint as ``--init`` this is the 'VAE pretrain only' row of
  the representation ablation; with an untrained VAE, the 'random init' row.

``reinit`` first draws the rest of the planner (projector, ego encoder, decoder, heads) afresh from
``seed``: a planner trained from a checkpoint that already holds one (a fine-tuned world model's)
then starts from the same place as one trained after the world-model phase.

Targets per row: the expert trajectory (soft imitation over anchors, offset on the nearest) and the
cached PDM sub-scores (NC, DAC, EP, TTC, comfort) of every anchor.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from model.adapter import VisualAdapter
from model.planner import MultiModalPlanner, planner_loss
from model.training.common import freeze
from model.training.frame_cache import FrameCache
from model.training.latent_cache import LatentCache
from model.training.trainer import Objective
from model.trajectory_encoder import TrajectoryEncoder
from model.worlddrive import WorldDrive

REPRESENTATIONS = ("inherited", "finetune", "scratch")


def prepare_planner(model: WorldDrive, representation: str, seed: int = 0, reinit: bool = False) -> None:
    """Set up the planner for ``representation`` (in place), after fresh weights if ``reinit``."""
    if representation not in REPRESENTATIONS:
        raise ValueError(f"representation must be one of {list(REPRESENTATIONS)}, got {representation!r}")
    if reinit:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            fresh = MultiModalPlanner(model.config, model.planner.anchors.detach().clone())
        model.planner.load_state_dict(fresh.state_dict())
    planner = model.planner
    if representation in ("inherited", "finetune"):
        planner.inherit(
            model.trajectory_encoder, model.world_model.patch_proj, model.world_model.condition_proj
        )
        return
    config = model.config
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model.adapter.load_state_dict(VisualAdapter(config.adapter_hidden).state_dict())
        planner.trajectory_encoder.load_state_dict(
            TrajectoryEncoder(config.trajectory_hidden, config.trajectory_dim).state_dict()
        )
        for module in (planner.wm_proj, planner.traj_wm_proj):
            module.reset_parameters()


class PlannerObjective(Objective):
    """L_plan over cached history latents, ego status, expert and per-anchor PDM targets.

    ``latents``: history latents at the planner's image size; ``frames``: the full frame cache of
    the same rows (ego status, expert, PDM targets), which is at the world-model size.
    """

    def __init__(
        self, model: WorldDrive, latents: LatentCache, frames: FrameCache, representation: str = "inherited"
    ) -> None:
        super().__init__()
        self.planner = model.planner
        self.adapter = model.adapter
        self.latents = latents
        self.frames = frames
        self.dataset_size = len(latents)
        self.frozen: list[nn.Module] = []
        if representation == "inherited":
            self.frozen = [self.adapter, *self.planner.frozen_modules()]
        elif representation == "finetune":
            self.frozen = [self.adapter]
            for module in self.planner.frozen_modules():
                module.requires_grad_(True)
        else:
            self.adapter.requires_grad_(True)
        for module in self.frozen:
            freeze(module)

    def on_train_start(self) -> None:
        for module in self.frozen:
            module.eval()

    def make_batch(self, indices: np.ndarray, step: int) -> dict[str, torch.Tensor]:
        rows = np.sort(indices)
        return {
            "history": torch.from_numpy(np.stack([self.latents.history[i] for i in rows])),
            "ego": torch.from_numpy(np.stack([self.frames.ego[i] for i in rows])),
            "expert": torch.from_numpy(np.stack([self.frames.expert[i] for i in rows])),
            "sims": torch.from_numpy(np.stack([self.frames.anchor_sims[i] for i in rows])),
        }

    def forward(self, batch, generator):
        adapted = self.adapter(batch["history"].float())
        output = self.planner(adapted, batch["ego"].float())
        loss, parts = planner_loss(output, self.planner.anchors, batch["expert"].float(), batch["sims"])
        return loss, parts
