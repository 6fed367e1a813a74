"""Trajectory vocabulary: k-means anchors over (N, 8, 3) ego-frame trajectories.

Every nearest-anchor question in WorldDrive uses ONE distance, :func:`anchor_distances`: the L2 norm
of the flattened 24-d difference (x, y, heading of all 8 poses). The authors' code is inconsistent
here and uses two: ``get_traj_indices_offset`` in ``ta_dwm/models/traj_enc_navsim.py`` (TA-DWM
training) takes the distance of the last pose (x, y, heading), the one in
``navsim/agents/worlddrive/worlddrive_planner.py`` (the agent) the sum of the xy distances over the 8
poses. We use the planner's imitation/offset distance (``worlddrive_planner.py``) everywhere: for the
planner's soft targets and offset targets and for picking the top-K anchors of a trajectory token.

Normalisation (``norm_odo`` of the authors' ``worlddrive_planner.py``) maps x, y, heading to about
[-1, 1]; it applies to anchors only, offsets stay in metres/radians.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.types import NUM_POSES, POSE_INTERVAL_S

DEFAULT_NUM_ANCHORS = 256
# norm_odo (the authors' worlddrive_planner.py): value_n = 2 (value - low) / span - 1.
NORM_LOW = (-1.57, -19.68, -1.67)
NORM_SPAN = (66.74, 42.0, 3.53)

KINEMATIC_SOURCE = "kinematic-synthetic-v1"
_ASSET_DIR = Path(__file__).resolve().parent / "assets"
KINEMATIC_ANCHORS_FILE = _ASSET_DIR / "kinematic_anchors_256.npy"


def normalize_poses(poses: torch.Tensor) -> torch.Tensor:
    """``norm_odo``: (..., 3) poses in metres/radians -> about [-1, 1] per dimension."""
    low = poses.new_tensor(NORM_LOW)
    span = poses.new_tensor(NORM_SPAN)
    return 2.0 * (poses - low) / span - 1.0


def anchor_distances(trajectories: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """The one WorldDrive distance: L2 over the flattened 24-d (x, y, heading) difference.

    trajectories (B, 8, 3), anchors (N, 8, 3) -> (B, N).
    """
    flat_t = trajectories.reshape(trajectories.shape[0], -1).float()
    flat_a = anchors.reshape(anchors.shape[0], -1).float().to(flat_t.device)
    return torch.cdist(flat_t[None], flat_a[None], compute_mode="donot_use_mm_for_euclid_dist")[0]


def xy_path_distances(trajectories: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """The authors' agent-side token distance: the sum over the 8 poses of the xy Euclidean distance
    (heading ignored; ``TrajEncoder.get_traj_indices_offset`` in
    ``navsim/agents/worlddrive/worlddrive_planner.py``).
    trajectories (B, 8, 3), anchors (N, 8, 3) -> (B, N)."""
    diffs = trajectories[:, None, :, :2].float() - anchors[None, :, :, :2].float().to(trajectories.device)
    return torch.sqrt((diffs**2).sum(dim=-1)).sum(dim=-1)


TOKEN_METRICS = ("l2", "xy_path")


def nearest_anchors(
    trajectories: torch.Tensor, anchors: torch.Tensor, k: int, metric: str = "l2"
) -> torch.Tensor:
    """Indices (B, k) of the k nearest anchors, nearest first: under :func:`anchor_distances` (``l2``), or
    :func:`xy_path_distances` (``xy_path``, the authors' world-model tokens at inference)."""
    if metric == "xy_path":
        distances = xy_path_distances(trajectories, anchors)
    elif metric == "l2":
        distances = anchor_distances(trajectories, anchors)
    else:
        raise ValueError(f"metric must be one of {list(TOKEN_METRICS)}, got {metric!r}")
    return torch.topk(distances, k, dim=1, largest=False, sorted=True).indices


def synthesize_kinematic_trajectories(num: int = 20000, seed: int = 0) -> np.ndarray:
    """Plausible ego trajectories (num, 8, 3) from constant speed / curvature / acceleration profiles.

    Each sample integrates a unicycle at 0.05 s steps from the ego origin with an initial speed in
    [0, 16] m/s, a constant longitudinal acceleration in [-3, 2] m/s^2 (speed clipped at 0) and a
    yaw rate that is either constant or ramps linearly (lane change / turn entry), and keeps the
    poses at 0.5 .. 4.0 s. This is the stand-in expert set until benchmark trajectories exist.
    """
    rng = np.random.default_rng(seed)
    dt = 0.05
    steps_per_pose = round(POSE_INTERVAL_S / dt)
    total = steps_per_pose * NUM_POSES
    speed0 = rng.uniform(0.0, 16.0, num) * np.where(rng.random(num) < 0.08, 0.0, 1.0)
    accel = rng.uniform(-3.0, 2.0, num)
    max_rate = np.clip(4.0 / np.maximum(speed0, 1.0), 0.0, 0.6)  # lateral accel <= ~4 m/s^2
    rate_start = rng.uniform(-1.0, 1.0, num) * max_rate * (rng.random(num) < 0.7)
    rate_end = np.where(rng.random(num) < 0.5, rate_start, rng.uniform(-1.0, 1.0, num) * max_rate)
    x = np.zeros(num)
    y = np.zeros(num)
    heading = np.zeros(num)
    speed = speed0.copy()
    poses = np.zeros((num, NUM_POSES, 3))
    for step in range(1, total + 1):
        fraction = step / total
        yaw_rate = rate_start + (rate_end - rate_start) * fraction
        speed = np.maximum(speed + accel * dt, 0.0)
        heading = heading + yaw_rate * dt * np.minimum(speed / 2.0, 1.0)
        x = x + speed * np.cos(heading) * dt
        y = y + speed * np.sin(heading) * dt
        if step % steps_per_pose == 0:
            poses[:, step // steps_per_pose - 1] = np.stack([x, y, heading], axis=1)
    return poses.astype(np.float32)


@dataclass
class TrajectoryVocabulary:
    """N anchor trajectories (N, 8, 3) and where they came from."""

    anchors: np.ndarray
    source: str = "custom"

    def __post_init__(self) -> None:
        self.anchors = np.asarray(self.anchors, dtype=np.float32)
        if self.anchors.ndim != 3 or self.anchors.shape[1:] != (NUM_POSES, 3):
            raise ValueError(f"anchors must have shape (N, {NUM_POSES}, 3), got {self.anchors.shape}")
        if not np.all(np.isfinite(self.anchors)):
            raise ValueError("anchors must be finite")

    def __len__(self) -> int:
        return self.anchors.shape[0]

    @classmethod
    def fit(
        cls,
        trajectories: np.ndarray,
        num_anchors: int = DEFAULT_NUM_ANCHORS,
        seed: int = 0,
        source: str = "fit",
    ) -> TrajectoryVocabulary:
        """k-means (scikit-learn) over flattened (N, 8, 3) trajectories -> ``num_anchors`` centroids."""
        from sklearn.cluster import KMeans  # only when fitting: loading a model needs no sklearn

        data = np.asarray(trajectories, dtype=np.float64)
        if data.ndim != 3 or data.shape[1:] != (NUM_POSES, 3):
            raise ValueError(f"trajectories must have shape (N, {NUM_POSES}, 3), got {data.shape}")
        if data.shape[0] < num_anchors:
            raise ValueError(f"need at least {num_anchors} trajectories for {num_anchors} anchors")
        kmeans = KMeans(n_clusters=num_anchors, n_init=1, random_state=seed, max_iter=300)
        kmeans.fit(data.reshape(data.shape[0], -1))
        centers = kmeans.cluster_centers_.reshape(num_anchors, NUM_POSES, 3)
        # A stable order: by endpoint x then y, so saved vocabularies diff cleanly.
        order = np.lexsort((centers[:, -1, 1], centers[:, -1, 0]))
        return cls(centers[order].astype(np.float32), source=source)

    @classmethod
    def kinematic(cls, num_anchors: int = DEFAULT_NUM_ANCHORS) -> TrajectoryVocabulary:
        """The default vocabulary: k-means over :func:`synthesize_kinematic_trajectories`.

        The 256-anchor version ships precomputed (``model/assets``); other sizes are fitted here.
        Replace it with ``TrajectoryVocabulary.fit(expert_trajectories)`` on benchmark data.
        """
        if num_anchors == DEFAULT_NUM_ANCHORS and KINEMATIC_ANCHORS_FILE.exists():
            return cls(np.load(KINEMATIC_ANCHORS_FILE), source=KINEMATIC_SOURCE)
        return cls.fit(synthesize_kinematic_trajectories(), num_anchors, seed=0, source=KINEMATIC_SOURCE)

    def to_dict(self) -> dict:
        return {"source": self.source, "anchors": np.round(self.anchors.astype(np.float64), 6).tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> TrajectoryVocabulary:
        return cls(np.asarray(data["anchors"], dtype=np.float32), source=str(data.get("source", "custom")))

    def save(self, path: str | Path) -> None:
        """Write the vocabulary as JSON (anchors in metres/radians)."""
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> TrajectoryVocabulary:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def tensor(self) -> torch.Tensor:
        return torch.from_numpy(self.anchors.copy())


def write_kinematic_asset() -> Path:
    """Regenerate the shipped default 256-anchor file (``python -m model.vocabulary``)."""
    vocabulary = TrajectoryVocabulary.fit(synthesize_kinematic_trajectories(), DEFAULT_NUM_ANCHORS, seed=0)
    _ASSET_DIR.mkdir(exist_ok=True)
    np.save(KINEMATIC_ANCHORS_FILE, vocabulary.anchors)
    return KINEMATIC_ANCHORS_FILE


if __name__ == "__main__":
    print(write_kinematic_asset())
