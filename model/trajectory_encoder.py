"""Multi-modal trajectory encoder (paper Sec. 3.1, Eq. 1): c = E_a(norm(V_K)) + E_o(Y - V_K).

Shapes as ``TrajEncoder`` in the authors' ``navsim/agents/worlddrive/worlddrive_planner.py``.

E_a encodes a normalised anchor and E_o a raw offset, both Mlp(24 -> hidden -> dim, GELU, LN).
A trajectory Y becomes K tokens from its K nearest anchors (the one distance of
:mod:`model.vocabulary`); a planner candidate (anchor a_k, predicted offset d_k) becomes
E_a(norm(a_k)) + E_o(d_k). The planner's anchor queries use E_a alone.
"""

from __future__ import annotations

import torch
from torch import nn

from model.layers import Mlp
from model.types import NUM_POSES
from model.vocabulary import nearest_anchors, normalize_poses

POSE_FEATURES = NUM_POSES * 3


class TrajectoryEncoder(nn.Module):
    """Anchor encoder E_a and offset encoder E_o."""

    def __init__(self, hidden: int, dim: int) -> None:
        super().__init__()
        self.anchor_encoder = Mlp(POSE_FEATURES, hidden, dim)
        self.offset_encoder = Mlp(POSE_FEATURES, hidden, dim)

    def encode_anchors(self, anchors: torch.Tensor) -> torch.Tensor:
        """anchors (..., 8, 3) in metres/radians -> (..., dim) of the normalised anchors."""
        return self.anchor_encoder(normalize_poses(anchors).flatten(-2))

    def encode_offsets(self, offsets: torch.Tensor) -> torch.Tensor:
        """offsets (..., 8, 3) raw -> (..., dim)."""
        return self.offset_encoder(offsets.flatten(-2))

    def encode_candidates(self, anchors: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """(B, K, 8, 3) anchors and offsets -> (B, K, dim) candidate tokens e_k."""
        return self.encode_anchors(anchors) + self.encode_offsets(offsets)

    def forward(
        self, trajectories: torch.Tensor, anchors: torch.Tensor, k: int, metric: str = "l2"
    ) -> torch.Tensor:
        """trajectories (B, 8, 3), vocabulary anchors (N, 8, 3) -> K tokens (B, k, dim); ``metric`` picks
        the nearest anchors (:func:`model.vocabulary.nearest_anchors`)."""
        indices = nearest_anchors(trajectories, anchors, k, metric)  # (B, k)
        chosen = anchors.to(trajectories.device)[indices]  # (B, k, 8, 3)
        return self.encode_candidates(chosen, trajectories[:, None].to(chosen.dtype) - chosen)
