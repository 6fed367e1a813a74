"""Phase 3: the Future-aware Rewarder (paper Sec. 3.3, its losses Sec. 3.4; supplementary
'Future-aware Rewarder').

Candidates come from the frozen planner: its top-16 anchors by the score S, as anchor + predicted
offset, each PDM-scored against the true scene. Seven are kept per row: the top-1, the 3
lowest-PDMS and 3 drawn at random from the rest (``sampling="paper"``); or, as an ablation, the
served top-5 that the rewarder chooses among at inference and the 2 lowest-PDMS of the rest
(``sampling="served"``). Targets: true PDMS (the Bradley-Terry oracle,
L_reward) and, for L_align, the frozen simulating TA-DiT's one-step future latents for each
candidate (time-averaged; all candidates of a row share one noise draw, as ``forward_wm`` in the
authors' ``navsim/agents/worlddrive/worlddrive_agent.py``), from
:meth:`model.worlddrive.WorldDrive.world_model_targets_from_latents`, the function inference's
``world_model_targets`` runs too: with ``simulation_world_model`` the simulation model's own
adapter, trajectory encoder and TA-DiT at the world-model size, else the one world model's. Both are computed
once (:func:`prepare_candidates`, cached as ``.npy``) since everything upstream is frozen.
The rewarder's candidate-token standardisation is fitted on these candidates first. Loss = L_reward
+ ``align_weight`` x L_align (weights 1 and 1 in the authors' code); with
``align_weight`` 0 the rewarder learns from trajectory features alone (an ablation row).
"""

from __future__ import annotations

import json
import multiprocessing
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.data.generate import make_sample
from model.data.sources import sample_at
from model.evaluation.pdm import PDMScorer
from model.planner import select_top_k
from model.rewarder import alignment_loss, reward_loss
from model.training.frame_cache import FrameCache
from model.training.latent_cache import LatentCache
from model.training.trainer import Objective
from model.types import NUM_POSES
from model.worlddrive import WorldDrive

POOL_SIZE = 16  # top-16 by S
NUM_LOW = 3
NUM_RANDOM = 3
NUM_CANDIDATES = 1 + NUM_LOW + NUM_RANDOM
CANDIDATE_SAMPLINGS = ("paper", "served")
CANDIDATE_FILES = ("anchors", "offsets", "pdms", "targets")


def choose_candidates(
    pdms: np.ndarray, rng: np.random.Generator, sampling: str = "paper", served_k: int = 5
) -> np.ndarray:
    """Indices into a row's score-ordered pool of ``NUM_CANDIDATES``.

    ``paper``: [0 (top-1), the 3 lowest PDMS of the rest, 3 random others]. ``served``: [0 ..
    served_k-1 (the top-K the rewarder picks from when served, ``config.topk``), the lowest PDMS of
    the rest to fill up]; ``rng`` is unused.
    """
    if sampling == "served":
        if not 1 <= served_k < NUM_CANDIDATES:
            raise ValueError(f"served_k must be within 1..{NUM_CANDIDATES - 1}, got {served_k}")
        rest = np.arange(served_k, len(pdms))
        low = rest[np.argsort(pdms[rest], kind="stable")[: NUM_CANDIDATES - served_k]]
        return np.concatenate([np.arange(served_k), low])
    if sampling != "paper":
        raise ValueError(f"sampling must be one of {CANDIDATE_SAMPLINGS}, got {sampling!r}")
    rest = np.arange(1, len(pdms))
    low = rest[np.argsort(pdms[rest], kind="stable")[:NUM_LOW]]
    others = np.setdiff1d(rest, low)
    chosen = rng.choice(others, size=NUM_RANDOM, replace=False)
    return np.concatenate([[0], low, chosen])


_SCORER_STATE: dict = {}


def _init_scorer(split: str, data: str = "procedural") -> None:
    torch.set_num_threads(1)
    _SCORER_STATE["split"] = split
    _SCORER_STATE["data"] = data


def _score_pool(job: tuple[int, np.ndarray]) -> np.ndarray:
    index, trajectories = job
    data = _SCORER_STATE.get("data", "procedural")
    split = _SCORER_STATE["split"]
    sample = make_sample(split, index) if data == "procedural" else sample_at(data, split, index)
    return PDMScorer().score(trajectories.astype(np.float64), sample.scorer_context()).pdms.astype(np.float32)


@torch.no_grad()
def prepare_candidates(
    model: WorldDrive,
    latents: LatentCache,
    frames: FrameCache,
    out_dir: str | Path,
    count: int | None = None,
    seed: int = 0,
    batch_size: int = 32,
    workers: int = 2,
    progress: bool = True,
    sampling: str = "paper",
    planner_latents: LatentCache | None = None,
) -> Path:
    """Write the rewarder's candidates and targets for rows ``0 .. count-1`` into ``out_dir``.

    ``latents``: history latents at the world-model size (the TA-DiT's input for the L_align
    targets); ``planner_latents``: the same rows at the planner size (the planner's input; None:
    ``latents``, when the two sizes are equal). Candidates already there are reused when their count
    and sampling match, else computed again.
    """
    if sampling not in CANDIDATE_SAMPLINGS:
        raise ValueError(f"sampling must be one of {CANDIDATE_SAMPLINGS}, got {sampling!r}")
    out = Path(out_dir)
    count = len(latents) if count is None else min(count, len(latents))
    meta_path = out / "candidates.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        if (meta.get("count"), meta.get("sampling", "paper")) == (count, sampling):
            return out
    out.mkdir(parents=True, exist_ok=True)
    model.eval()
    planner_latents = latents if planner_latents is None else planner_latents
    latent_shape = latents.history.shape[2:]
    result = {
        "anchors": np.zeros((count, NUM_CANDIDATES, NUM_POSES, 3), np.float32),
        "offsets": np.zeros((count, NUM_CANDIDATES, NUM_POSES, 3), np.float32),
        "pdms": np.zeros((count, NUM_CANDIDATES), np.float32),
        "targets": np.zeros((count, NUM_CANDIDATES, *latent_shape), np.float32),
    }
    context = multiprocessing.get_context("spawn")
    pool = context.Pool(workers, _init_scorer, (frames.spec.split, frames.spec.data)) if workers > 1 else None
    if pool is None:
        _init_scorer(frames.spec.split, frames.spec.data)
    bar = tqdm(total=count, desc="rewarder candidates", disable=not progress)
    try:
        for start in range(0, count, batch_size):
            rows = np.arange(start, min(start + batch_size, count))
            history = torch.from_numpy(np.stack([planner_latents.history[i] for i in rows]))
            ego = torch.from_numpy(np.stack([frames.ego[i] for i in rows])).to(model.device)
            adapted = model.adapter(history.to(model.device))
            top = select_top_k(model.planner(adapted, ego), model.anchors, POOL_SIZE)
            # The simulating TA-DiT reads the world-model size.
            world = history
            if planner_latents is not latents:
                world = torch.from_numpy(np.stack([latents.history[i] for i in rows]))
            trajectories = top.trajectories.cpu().numpy()
            jobs = [(int(i), trajectories[j]) for j, i in enumerate(rows)]
            pool_pdms = (
                pool.map(_score_pool, jobs) if pool is not None else [_score_pool(job) for job in jobs]
            )
            rngs = [np.random.default_rng([seed, int(i)]) for i in rows]
            chosen = np.stack(
                [
                    choose_candidates(p, r, sampling, model.config.topk)
                    for p, r in zip(pool_pdms, rngs, strict=True)
                ]
            )
            pick = torch.from_numpy(chosen).to(model.device)
            gather = pick[..., None, None].expand(-1, -1, NUM_POSES, 3)
            anchors = torch.gather(top.anchors, 1, gather)
            offsets = torch.gather(top.offsets, 1, gather)
            targets = model.world_model_targets_from_latents(
                world, anchors + offsets, [seed * 100_003 + int(i) for i in rows]
            )
            result["anchors"][rows] = anchors.cpu().numpy()
            result["offsets"][rows] = offsets.cpu().numpy()
            result["pdms"][rows] = np.stack([p[c] for p, c in zip(pool_pdms, chosen, strict=True)])
            result["targets"][rows] = targets.cpu().numpy()
            bar.update(len(rows))
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    for name, array in result.items():
        np.save(out / f"{name}.npy", array)
    meta = {"count": count, "seed": seed, "sampling": sampling, "frames": frames.root.name}
    meta_path.write_text(json.dumps(meta))
    return out


class RewarderObjective(Objective):
    """L_reward + align_weight x L_align on the prepared candidates, planner and encoders frozen.

    ``latents``: the history latents the planner reads (at the planner size; its visual tokens are
    the rewarder's scene input). The L_align targets, at the world-model size, are prepared.
    """

    def __init__(
        self, model: WorldDrive, latents: LatentCache, candidates_dir: str | Path, align_weight: float = 1.0
    ) -> None:
        super().__init__()
        self.rewarder = model.rewarder
        self.planner = model.planner
        self.adapter = model.adapter
        for module in (self.planner, self.adapter):
            module.requires_grad_(False)
        # The encoder of the candidates e_k (the config's rewarder_candidate_encoder), frozen.
        self.encode_candidates = model.candidate_encoder.encode_candidates
        self.latents = latents
        root = Path(candidates_dir)
        self.candidates = {name: np.load(root / f"{name}.npy", mmap_mode="r") for name in CANDIDATE_FILES}
        self.align_weight = align_weight
        self.dataset_size = len(self.candidates["pdms"])
        # Standardise e_k with the statistics of these candidates (the encoder is frozen, so they are
        # constants; a resumed run restores the same values from its state).
        with torch.no_grad():
            tokens = self.encode_candidates(
                torch.from_numpy(np.array(self.candidates["anchors"])),
                torch.from_numpy(np.array(self.candidates["offsets"])),
            )
        self.rewarder.fit_candidate_normalization(tokens)

    def on_train_start(self) -> None:
        self.planner.eval()
        self.adapter.eval()

    def make_batch(self, indices: np.ndarray, step: int) -> dict[str, torch.Tensor]:
        batch = {
            name: torch.from_numpy(np.stack([array[i] for i in indices]))
            for name, array in self.candidates.items()
        }
        batch["history"] = torch.from_numpy(np.stack([self.latents.history[i] for i in indices]))
        return batch

    def forward(self, batch, generator):
        with torch.no_grad():
            visual = self.planner.visual_tokens(self.adapter(batch["history"].float()))
            tokens = self.encode_candidates(batch["anchors"], batch["offsets"])
        output = self.rewarder(visual, tokens)
        rank = reward_loss(output.rewards, batch["pdms"])
        align = alignment_loss(output.future_latents, batch["targets"])
        loss = rank + self.align_weight * align
        agreement = _pair_accuracy(output.rewards.detach(), batch["pdms"])
        return loss, {"reward": rank, "align": align, "pair_accuracy": agreement}


def _pair_accuracy(rewards: torch.Tensor, pdms: torch.Tensor) -> torch.Tensor:
    """Share of strictly ordered PDMS pairs the rewards order the same way."""
    better = (pdms[:, :, None] - pdms[:, None, :]) > 0.0005
    agree = (rewards[:, :, None] > rewards[:, None, :]) & better
    return agree.sum() / better.sum().clamp_min(1)
