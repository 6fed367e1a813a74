"""The Future-aware Rewarder (paper Sec. 3.3) and its losses L_align and L_reward (Sec. 3.4).

Shapes as ``TrajWorldRefiner`` in the authors' ``navsim/agents/worlddrive/worlddrive_refiner.py``.

The candidate tokens e_k are first standardised per feature with statistics of the training
candidates (buffers fitted by the rewarder phase; identity in a checkpoint that predates them).
M learnable future-scene queries (one per world-model latent pixel, with 2D sin-cos positions)
decode, for each candidate k, over memory [planner visual tokens; e_k] into a future scene latent
F_k (B, K, M, d). ``latent_proj`` maps F_k into the world model's latent space (16 channels, for
distillation, L_align). A trajectory decoder with e_k as its one query reads F_k; g_k = h_k +
mean(F_k); an MLP gives the scalar reward r_k. The plan is argmax_k r_k. The authors'
``worlddrive_refiner.py`` builds three reward heads but uses and trains only the first (the other two,
named NC and DAC, get no loss); we build the one that is used.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model.layers import TransformerDecoder, head, init_normal, query_positions_authors, sincos_2d
from model.presets import LATENT_CHANNELS, WorldDriveConfig

# Bradley-Terry pair selection (``PairwiseRankingLoss`` in the authors'
# navsim/agents/worlddrive/worlddrive_agent.py): PDMS margin and the hard-pair weight.
PAIR_MARGIN = 0.0005
HARD_PAIR_WEIGHT = 5.0
HARD_LOW_PDMS = 0.6
HARD_HIGH_PDMS = 0.98


@dataclass
class RewarderOutput:
    rewards: torch.Tensor  # (B, K)
    future_latents: torch.Tensor  # (B, K, 16, h, w): latent_proj(F_k), the distillation prediction


class FutureAwareRewarder(nn.Module):
    """Rewards K candidates from the scene tokens and each candidate's trajectory token."""

    def __init__(self, config: WorldDriveConfig) -> None:
        super().__init__()
        d = config.planner_dim
        self.latent_size = config.world_model_latent_size
        # 0. Per-feature standardisation of the candidate tokens e_k (saved, not learnt; identity until
        #    fitted). The frozen trajectory encoder's tokens share a large common part and differ
        #    between candidates by a small fraction of it; read raw, the rewarder did not learn to rank.
        self.candidate_mean: torch.Tensor
        self.candidate_std: torch.Tensor
        self.query_positions: torch.Tensor
        self.register_buffer("candidate_mean", torch.zeros(d))
        self.register_buffer("candidate_std", torch.ones(d))
        # 1. Future-scene queries with positions over the world-model latent grid.
        self.future_queries = nn.Embedding(config.num_future_queries, d)
        positions = query_positions_authors if config.authors_positions else sincos_2d
        self.register_buffer("query_positions", positions(d, *self.latent_size), persistent=False)
        # 2. Future-scene decoder and the projection into the world model's latent space.
        self.scene_decoder = TransformerDecoder(d, config.scene_decoder)
        self.latent_proj = nn.Linear(d, LATENT_CHANNELS)
        # 3. Future-aware trajectory decoder and the reward MLP.
        self.trajectory_decoder = TransformerDecoder(d, config.trajectory_decoder)
        self.reward_head = head(d, config.reward_head_hidden, 1)
        init_normal(self)
        self._query_cache: tuple[tuple, tuple[torch.Tensor, torch.Tensor]] | None = None

    @torch.no_grad()
    def fit_candidate_normalization(self, candidate_tokens: torch.Tensor) -> None:
        """Set the standardisation from training candidate tokens (..., d): per-feature mean and std."""
        flat = candidate_tokens.detach().float().reshape(-1, candidate_tokens.shape[-1])
        self.candidate_mean.copy_(flat.mean(dim=0))
        self.candidate_std.copy_(flat.std(dim=0).clamp_min(1e-6))

    def train(self, mode: bool = True) -> FutureAwareRewarder:
        self._query_cache = None
        return super().train(mode)

    def clear_query_cache(self) -> None:
        """Forget the cached query block (after changing weights in eval mode)."""
        self._query_cache = None

    def scene_queries(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The M future-scene queries with positions (M, d) and, in eval mode without gradients, the
        scene decoder's first self-attention block over them: constants of the weights, computed once
        per device and autocast state."""
        queries = self.future_queries.weight + self.query_positions
        if self.training or torch.is_grad_enabled():
            return queries, None
        device = queries.device
        key = (device, torch.get_autocast_dtype(device.type), torch.is_autocast_enabled(device.type))
        if self._query_cache is None or self._query_cache[0] != key:
            self._query_cache = (key, (queries, self.scene_decoder.first_self_block(queries)))
        return self._query_cache[1]

    def forward(self, visual_tokens: torch.Tensor, candidate_tokens: torch.Tensor) -> RewarderOutput:
        """visual_tokens (B, T, d) from the planner; candidate_tokens (B, K, d) -> rewards (B, K)."""
        batch, num_candidates, d = candidate_tokens.shape
        dtype = visual_tokens.dtype
        standardized = (candidate_tokens.float() - self.candidate_mean) / self.candidate_std
        candidates = standardized.to(dtype).reshape(batch * num_candidates, 1, d)
        visual = (
            visual_tokens[:, None].expand(-1, num_candidates, -1, -1).reshape(batch * num_candidates, -1, d)
        )
        memory = torch.cat([visual, candidates], dim=1)  # (BK, T + 1, d)
        queries, first_block = self.scene_queries()
        scene = self.scene_decoder(
            queries.to(dtype).expand(batch * num_candidates, -1, -1), memory, first_block
        )  # (BK, M, d)
        trajectory = self.trajectory_decoder(candidates, scene)[:, 0]  # (BK, d)
        fused = trajectory + scene.mean(dim=1)
        rewards = self.reward_head(fused).float().view(batch, num_candidates)
        height, width = self.latent_size
        latents = self.latent_proj(scene).float()  # (BK, M, 16)
        latents = latents.transpose(1, 2).reshape(batch, num_candidates, LATENT_CHANNELS, height, width)
        return RewarderOutput(rewards=rewards, future_latents=latents)


def alignment_loss(predicted: torch.Tensor, world_model_latents: torch.Tensor) -> torch.Tensor:
    """L_align: MSE between latent_proj(F_k) (B, K, 16, h, w) and the stop-gradient TA-DiT target.

    The target is the frozen world model's generated future latents (B, K, 3, 16, h, w) for each
    candidate, averaged over the 3 future frames (as the authors' ``forward_wm``), or already averaged
    (B, K, 16, h, w).
    """
    target = world_model_latents.detach().float()
    if target.dim() == predicted.dim() + 1:
        target = target.mean(dim=2)
    return F.mse_loss(predicted.float(), target)


def reward_loss(rewards: torch.Tensor, pdms: torch.Tensor) -> torch.Tensor:
    """L_reward, Bradley-Terry over preference pairs (paper Sec. 3.4; the authors' ``PairwiseRankingLoss``).

    Notation: for every ordered pair (i, j) of a row's candidates with PDMS_i - PDMS_j > 0.0005,
    the term is -w_ij log sigmoid(r_i - r_j), w_ij = 5 if PDMS_j < 0.6 or PDMS_j > 0.98 else 1;
    L = sum of terms / (number of valid pairs + 1e-8). rewards, pdms: (B, K).
    """
    margin = pdms[:, :, None] - pdms[:, None, :]  # (B, K, K): i better than j
    valid = margin > PAIR_MARGIN
    loser = pdms[:, None, :].expand_as(margin)
    weight = torch.where((loser < HARD_LOW_PDMS) | (loser > HARD_HIGH_PDMS), HARD_PAIR_WEIGHT, 1.0)
    terms = -F.logsigmoid(rewards[:, :, None] - rewards[:, None, :]) * weight
    return (terms * valid).sum() / (valid.sum() + 1e-8)
