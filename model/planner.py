"""The multi-modal planner (paper Sec. 3.2) and its loss L_plan (Sec. 3.4, supplementary).

Shapes as ``TrajWorldPlanner`` in the authors' ``navsim/agents/worlddrive/worlddrive_planner.py``.

Visual tokens: adapted history latents -> last latent frame duplicated on channels (the DiT's
[noisy | condition] slots) -> the DiT patch conv (frozen copy) -> 1x1-conv Mlp -> N tokens of width
d, plus 2D sin-cos positions. Ego token: Linear(8 -> d) of ``EgoStatus.to_vector()``. Queries: the
256 normalised anchors through the frozen anchor encoder, the DiT's trajectory projection (frozen
copy) and an Mlp. A post-norm transformer decoder turns the queries, over memory [visual; ego],
into per-anchor features F; heads give offsets, imitation logits (on F + E_o(offset)) and five
simulation logits (on F), combined into the WoTE/NAVSIM log-sum score S.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from model.layers import (
    ConvMlp,
    Mlp,
    TransformerDecoder,
    head,
    init_normal,
    planner_positions_authors,
    sincos_2d,
)
from model.presets import LATENT_CHANNELS, PATCH_SIZE, WorldDriveConfig
from model.trajectory_encoder import POSE_FEATURES, TrajectoryEncoder
from model.types import EGO_STATUS_DIM, NUM_POSES, SIM_KEYS
from model.vocabulary import anchor_distances

SCORE_KEYS = ("imitation", "nc", "dac", "ttc", "comfort", "ep")
# S = 0.1 log p_im + 0.5 log NC + 0.5 log DAC + 1.0 log(5 TTC + 2 C + 5 EP).
SCORE_WEIGHTS = {"imitation": 0.1, "nc": 0.5, "dac": 0.5, "weighted": 1.0}
WEIGHTED_TERMS = {"ttc": 5.0, "comfort": 2.0, "ep": 5.0}
# L_plan weights of the authors' training script: CE 1, L1 offset 20, BCE 1 (itself times 5).
PLAN_LOSS_WEIGHTS = {"imitation": 1.0, "offset": 20.0, "simulation": 1.0}
SIM_BCE_SCALE = 5.0


@dataclass
class PlannerOutput:
    """Per-anchor planner results for a batch: N anchors, B rows."""

    features: torch.Tensor  # (B, N, d) decoder output F
    visual_tokens: torch.Tensor  # (B, T, d) memory tokens with positions, reused by the rewarder
    offsets: torch.Tensor  # (B, N, 8, 3)
    imitation_logits: torch.Tensor  # (B, N)
    sim_logits: torch.Tensor  # (B, N, 5) in SIM_KEYS order


def planner_scores(imitation_logits: torch.Tensor, sim_logits: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """The log-sum score S (the paper's r_plan, supplementary 'Multi-modal Trajectory Planner'; WoTE)
    and its sub-scores.

    Notation: p_im = softmax over anchors of the imitation logits; NC, DAC, TTC, C, EP = sigmoid of
    the simulation logits; S = 0.1 log p_im + 0.5 log NC + 0.5 log DAC + log(5 TTC + 2 C + 5 EP).
    Returns S (B, N) and {key: (B, N) probability} for SCORE_KEYS.
    """
    log_im = torch.log_softmax(imitation_logits.float(), dim=-1)
    sims = torch.sigmoid(sim_logits.float())
    sub = {"imitation": log_im.exp()}
    for index, key in enumerate(SIM_KEYS):
        sub[key] = sims[..., index]
    log_sig = F.logsigmoid(sim_logits.float())
    weighted = cast(torch.Tensor, sum(weight * sub[key] for key, weight in WEIGHTED_TERMS.items()))
    score = (
        SCORE_WEIGHTS["imitation"] * log_im
        + SCORE_WEIGHTS["nc"] * log_sig[..., SIM_KEYS.index("nc")]
        + SCORE_WEIGHTS["dac"] * log_sig[..., SIM_KEYS.index("dac")]
        + SCORE_WEIGHTS["weighted"] * torch.log(weighted)
    )
    return score, {key: sub[key] for key in SCORE_KEYS}


class MultiModalPlanner(nn.Module):
    """Scores the vocabulary's anchors against the scene and regresses an offset for each."""

    anchors: torch.Tensor  # (N, 8, 3) buffer: the vocabulary

    def __init__(self, config: WorldDriveConfig, anchors: torch.Tensor) -> None:
        super().__init__()
        d = config.planner_dim
        width = config.dit_width
        latent_h, latent_w = config.planner_latent_size
        # 1. Visual tokens: frozen copy of the DiT patch conv, then a trainable projector.
        self.wm_proj = nn.Conv2d(2 * LATENT_CHANNELS, width, kernel_size=PATCH_SIZE, stride=PATCH_SIZE)
        self.visual_projector = ConvMlp(
            width,
            width // 2,
            d,
            dropout=config.planner_decoder.dropout,
            timm_dropout=config.projector_dropout_timm,
        )
        positions = planner_positions_authors if config.authors_positions else sincos_2d
        self.register_buffer(
            "visual_positions", positions(d, latent_h // PATCH_SIZE, latent_w // PATCH_SIZE), persistent=False
        )
        # 2. Ego token.
        self.ego_status_encoder = nn.Linear(EGO_STATUS_DIM, d)
        # 3. Trajectory queries: frozen anchor/offset encoders and DiT condition projection copies.
        self.register_buffer("anchors", anchors.float().clone())
        self.trajectory_encoder = TrajectoryEncoder(config.trajectory_hidden, config.trajectory_dim)
        self.traj_wm_proj = nn.Linear(config.trajectory_dim, width)
        self.traj_projector = Mlp(width, width // 2, d)
        # 4. Decoder.
        self.decoder = TransformerDecoder(d, config.planner_decoder)
        # 5. Heads.
        self.offset_head = head(d, config.offset_head_hidden, POSE_FEATURES)
        self.imitation_head = head(d, config.imitation_head_hidden, 1)
        self.sim_heads = nn.ModuleList(head(d, config.sim_head_hidden, 1) for _ in SIM_KEYS)
        for module in (self.visual_projector, self.ego_status_encoder, self.traj_projector, self.decoder):
            init_normal(module)
        for head_module in (self.offset_head, self.imitation_head, self.sim_heads):
            init_normal(head_module)
        self._query_cache: tuple[tuple, tuple[torch.Tensor, torch.Tensor]] | None = None

    def inherit(
        self, trajectory_encoder: TrajectoryEncoder, patch_proj: nn.Conv2d, condition_proj: nn.Linear
    ) -> None:
        """Copy the world model's encoders and DiT projections in (the authors'
        ``initialize(from_world_model=True)`` of ``worlddrive_planner.py``)."""
        self.trajectory_encoder.load_state_dict(trajectory_encoder.state_dict())
        self.wm_proj.load_state_dict(patch_proj.state_dict())
        self.traj_wm_proj.load_state_dict(condition_proj.state_dict())
        self._query_cache = None

    def frozen_modules(self) -> list[nn.Module]:
        """Modules inherited from TA-DWM and frozen while the planner trains."""
        return [self.trajectory_encoder, self.wm_proj, self.traj_wm_proj]

    def train(self, mode: bool = True) -> MultiModalPlanner:
        self._query_cache = None
        return super().train(mode)

    def anchor_queries(self) -> torch.Tensor:
        """(N, d) decoder queries from the anchors."""
        encoded = self.trajectory_encoder.encode_anchors(self.anchors)
        return self.traj_projector(self.traj_wm_proj(encoded))

    def decoder_queries(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The anchor queries (N, d) and, in eval mode without gradients, the decoder's first
        self-attention block over them (N, d). Both depend on weights only, so there they are computed
        once per device and autocast state (``train()``, ``inherit`` and ``clear_query_cache`` drop them)."""
        if self.training or torch.is_grad_enabled():
            return self.anchor_queries(), None
        key = (self.anchors.device, torch.get_autocast_dtype(self.anchors.device.type), self._autocast_on())
        if self._query_cache is None or self._query_cache[0] != key:
            queries = self.anchor_queries()
            self._query_cache = (key, (queries, self.decoder.first_self_block(queries)))
        return self._query_cache[1]

    def _autocast_on(self) -> bool:
        return torch.is_autocast_enabled(self.anchors.device.type)

    def clear_query_cache(self) -> None:
        """Forget the cached anchor queries (after changing weights in eval mode)."""
        self._query_cache = None

    def visual_tokens(self, adapted_history: torch.Tensor) -> torch.Tensor:
        """(B, 2, 16, h, w) -> (B, h/2 * w/2, d) tokens with positions."""
        last = adapted_history[:, -1]
        features = self.visual_projector(self.wm_proj(torch.cat([last, last], dim=1)))
        tokens = features.flatten(2).transpose(1, 2)
        return tokens + self.visual_positions.to(tokens.dtype)

    def forward(self, adapted_history: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        """adapted_history (B, 2, 16, h, w), ego_status (B, 8) -> :class:`PlannerOutput` over N anchors."""
        batch = adapted_history.shape[0]
        visual = self.visual_tokens(adapted_history)
        ego = self.ego_status_encoder(ego_status.to(visual.dtype))[:, None]
        memory = torch.cat([visual, ego], dim=1)
        queries, first_block = self.decoder_queries()
        features = self.decoder(queries.to(visual.dtype).expand(batch, -1, -1), memory, first_block)
        offsets = self.offset_head(features).view(batch, -1, NUM_POSES, 3)
        offset_tokens = self.trajectory_encoder.encode_offsets(offsets.float()).to(features.dtype)
        imitation = self.imitation_head(features + offset_tokens).squeeze(-1)
        sims = torch.cat([sim_head(features) for sim_head in self.sim_heads], dim=-1)
        return PlannerOutput(features, visual, offsets.float(), imitation.float(), sims.float())


@dataclass
class TopK:
    """The planner's k best anchors per row, in descending score order."""

    indices: torch.Tensor  # (B, k)
    anchors: torch.Tensor  # (B, k, 8, 3)
    offsets: torch.Tensor  # (B, k, 8, 3)
    trajectories: torch.Tensor  # (B, k, 8, 3) = anchors + offsets
    scores: torch.Tensor  # (B, k)
    sub_scores: dict[str, torch.Tensor]  # key -> (B, k)


def select_top_k(output: PlannerOutput, anchors: torch.Tensor, k: int) -> TopK:
    """Top-k anchors by S with their offsets, trajectories and sub-scores (rank order = score order)."""
    score, sub = planner_scores(output.imitation_logits, output.sim_logits)
    top = torch.topk(score, k, dim=1, sorted=True)
    indices = top.indices
    chosen_anchors = anchors.to(indices.device)[indices]
    chosen_offsets = torch.gather(output.offsets, 1, indices[..., None, None].expand(-1, -1, NUM_POSES, 3))
    return TopK(
        indices=indices,
        anchors=chosen_anchors,
        offsets=chosen_offsets,
        trajectories=chosen_anchors + chosen_offsets,
        scores=top.values,
        sub_scores={key: torch.gather(value, 1, indices) for key, value in sub.items()},
    )


def planner_loss(
    output: PlannerOutput, anchors: torch.Tensor, expert: torch.Tensor, sim_targets: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_plan: soft-target CE + 20 * L1 offset + 5 * BCE on the sim heads.

    As ``forward_traj`` in the authors' ``navsim/agents/worlddrive/worlddrive_agent.py``, with the
    offset weight 20 of their ``scripts/training/run_worlddrive_planner.sh``.


    Notation: d_i = ||a_i - tau_gt|| (the vocabulary's 24-d L2); p = softmax(-d); CE = -sum p log
    softmax(cls); offset L1 on the nearest anchor i* = argmin d: |delta_i* - (tau_gt - a_i*)|;
    BCE between sigmoid(sim logits) and the per-anchor sub-score targets (B, N, 5 in SIM_KEYS order).
    Returns the total and its parts.
    """
    distances = anchor_distances(expert, anchors)  # (B, N)
    soft_target = torch.softmax(-distances, dim=-1)
    imitation = -(soft_target * torch.log_softmax(output.imitation_logits, dim=-1)).sum(-1).mean()
    nearest = distances.argmin(dim=1)
    rows = torch.arange(expert.shape[0], device=expert.device)
    offset_target = expert - anchors.to(expert.device)[nearest]
    offset = F.l1_loss(output.offsets[rows, nearest], offset_target)
    simulation = SIM_BCE_SCALE * F.binary_cross_entropy_with_logits(output.sim_logits, sim_targets.float())
    parts = {"imitation": imitation, "offset": offset, "simulation": simulation}
    total = cast(torch.Tensor, sum(PLAN_LOSS_WEIGHTS[key] * value for key, value in parts.items()))
    return total, parts
