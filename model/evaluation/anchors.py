"""The 256-anchor trajectory vocabulary: k-means over the TRAIN split's expert trajectories.

As WoTE's ``k_means_trajs.py`` (reference 2.1): flatten the (8, 3) futures to 24-d (metres and
radians unscaled), ``MiniBatchKMeans(K, random_state=0, batch_size=1000)``, reshape the centres to
(K, 8, 3). The result is a plain array; ``model.vocabulary`` may load it from the ``.npy`` file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.types import NUM_POSES

DEFAULT_NUM_ANCHORS = 256


def expert_trajectories(split: str, count: int, start: int = 0) -> np.ndarray:
    """(count, 8, 3) expert trajectories of samples ``start ..`` of ``split``."""
    from model.data.generate import make_sample

    return np.stack([make_sample(split, i).expert_trajectory for i in range(start, start + count)])


def fit_anchors(
    trajectories: np.ndarray, num_anchors: int = DEFAULT_NUM_ANCHORS, seed: int = 0
) -> np.ndarray:
    """(num_anchors, 8, 3) k-means centres of (M, 8, 3) trajectories, sorted by final x then y."""
    from sklearn.cluster import MiniBatchKMeans

    trajectories = np.asarray(trajectories, dtype=np.float64)
    if trajectories.ndim != 3 or trajectories.shape[1:] != (NUM_POSES, 3):
        raise ValueError(f"expected (M, {NUM_POSES}, 3) trajectories, got {list(trajectories.shape)}")
    if len(trajectories) < num_anchors:
        raise ValueError(f"need at least {num_anchors} trajectories to fit {num_anchors} anchors")
    kmeans = MiniBatchKMeans(n_clusters=num_anchors, random_state=seed, batch_size=1000, n_init=3)
    kmeans.fit(trajectories.reshape(len(trajectories), -1))
    centres = kmeans.cluster_centers_.reshape(num_anchors, NUM_POSES, 3)
    order = np.lexsort((centres[:, -1, 1], centres[:, -1, 0]))
    return centres[order]


def train_anchors(
    num_samples: int = 4096, num_anchors: int = DEFAULT_NUM_ANCHORS, cache_dir: str | Path | None = None
) -> np.ndarray:
    """Anchors fitted on the first ``num_samples`` train samples; cached as .npy under ``cache_dir``."""
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"anchors_train{num_samples}_k{num_anchors}.npy"
        if path.exists():
            return np.load(path)
    anchors = fit_anchors(expert_trajectories("train", num_samples), num_anchors)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, anchors)
    return anchors
