"""The benchmark's trajectory anchors: the vocabulary, each anchor's PDM scores, counterfactuals.

- :func:`train_anchors`: the 256-anchor vocabulary, k-means over the TRAIN split's expert
  trajectories. As WoTE's ``scripts/miscs/k_means_trajs.py``: flatten the (8, 3) futures to 24-d
  (metres and radians unscaled), ``MiniBatchKMeans(K, random_state=0, batch_size=1000)``, reshape
  the centres to (K, 8, 3). The result is a plain array; ``model.vocabulary`` may load it from the
  ``.npy`` file.
- :func:`anchor_targets`: the PDM scorer on every anchor of one sample (WoTE's per-anchor
  simulation targets), shared by the training cache and ``eval planner-heads``.
- :func:`counterfactual_anchor`: the anchor a sample's counterfactual future drives, shared by the
  training cache and ``eval world-model``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.data.generate import make_sample
from model.data.sample import DrivingSample
from model.evaluation.pdm import PDMScorer
from model.types import NUM_POSES, SIM_KEYS

DEFAULT_NUM_ANCHORS = 256
MIN_COUNTERFACTUAL_DISTANCE = 3.0  # 24-d L2 (model.vocabulary.anchor_distances) from the expert
COUNTERFACTUAL_SEED = 7_000_003


def expert_trajectories(split: str, count: int, start: int = 0) -> np.ndarray:
    """(count, 8, 3) expert trajectories of samples ``start ..`` of ``split``."""
    return np.stack([make_sample(split, i).expert_trajectory for i in range(start, start + count)])


def fit_anchors(
    trajectories: np.ndarray, num_anchors: int = DEFAULT_NUM_ANCHORS, seed: int = 0
) -> np.ndarray:
    """(num_anchors, 8, 3) k-means centres of (M, 8, 3) trajectories, sorted by final x then y."""
    from sklearn.cluster import MiniBatchKMeans  # only when fitting: a cached vocabulary needs no sklearn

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


def anchor_targets(sample: DrivingSample, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The PDM scorer on every anchor of one sample: (N, 5) float32 sub-scores in
    ``model.types.SIM_KEYS`` order (the planner's simulation targets) and (N,) float32 PDMS."""
    result = PDMScorer().score(anchors.astype(np.float64), sample.scorer_context())
    sims = np.stack([getattr(result, key) for key in SIM_KEYS], axis=-1)
    return sims.astype(np.float32), result.pdms.astype(np.float32)


def counterfactual_anchor(expert: np.ndarray, anchors: np.ndarray, split_seed: int) -> int:
    """The index of the anchor a sample's counterfactual drives (deterministic per sample).

    Drawn from the anchors at least ``MIN_COUNTERFACTUAL_DISTANCE`` (24-d L2) from the ``expert``
    trajectory (any anchor if none is that far), by a generator seeded with the sample's
    ``split_seed`` (``model.data.generate.split_seed``).
    """
    distances = np.linalg.norm((anchors - expert[None]).reshape(len(anchors), -1), axis=1)
    eligible = np.flatnonzero(distances >= MIN_COUNTERFACTUAL_DISTANCE)
    if len(eligible) == 0:
        eligible = np.arange(len(anchors))
    rng = np.random.default_rng([COUNTERFACTUAL_SEED, split_seed])
    return int(rng.choice(eligible))
