"""The four phases as functions (what ``worlddrive train ...`` runs) and the whole curriculum.

Each phase reads a WorldDrive checkpoint directory (``init``; the VAE phase may start from a fresh
preset), trains inside ``run_dir`` (``state.pt``, ``metrics.csv``, ``tensorboard/``; resumable) and
writes a checkpoint directory ``out``. Shared inputs are built on demand and cached under
``cache_dir``: the frame cache (rendered frames, per-anchor PDM targets), the latent cache of the
current VAE, and the rewarder's candidates. Under torchrun only rank 0 builds caches and writes
checkpoints; every rank trains its slice of each batch.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from model.data.sources import DEFAULT_TRAIN_SPLIT, as_spec, data_anchors
from model.evaluation.anchors import train_anchors
from model.presets import get_config
from model.rewarder import FutureAwareRewarder
from model.training.common import check_vocabulary, load_model, save_model
from model.training.distributed import DistributedContext, barrier, setup, teardown
from model.training.frame_cache import build_frame_cache
from model.training.latent_cache import build_latent_cache
from model.training.planner_phase import PlannerObjective, prepare_planner
from model.training.rewarder_phase import RewarderObjective, prepare_candidates
from model.training.schedule import PHASES, phase_defaults
from model.training.trainer import TrainConfig, train
from model.training.vae_phase import VAEObjective
from model.training.world_model_phase import WorldModelObjective


@dataclass(frozen=True)
class PhaseOptions:
    """Everything one phase needs; the CLI fills it from its arguments."""

    out: str
    run_dir: str
    init: str | None = None
    preset: str = "cpu"
    cache_dir: str = "runs/cache"
    train_samples: int = 6000
    future_samples: int | None = None  # rows with future latents (world model); None: all
    rewarder_samples: int | None = None  # rows the rewarder's candidates are prepared for; None: all
    candidates_dir: str | None = None  # where the rewarder's candidates live; None: run_dir/candidates
    reinit_planner: bool = False  # draw fresh planner weights from ``seed`` before the planner phase
    reinit_rewarder: bool = False  # draw fresh rewarder weights from ``seed`` (a second training seed)
    vocabulary_samples: int = 4096
    anchors_cache_dir: str = "var/cache"  # shared with `worlddrive eval baselines`
    steps: int = 100
    batch_size: int = 8
    lr: float = 3e-4
    warmup_steps: int = 0
    seed: int = 0
    resume: bool = True
    device: str | None = None
    workers: int = 2
    checkpoint_every: int = 100
    log_every: int = 10
    progress: bool = True
    # Phase-specific knobs.
    kl_weight: float = 1e-3
    crop: tuple[int, int] | None = None
    counterfactual_fraction: float = 0.5
    trajectory_adaln: bool = False  # add the TA-DiT's adaLN trajectory path before training
    keep_planner: bool = False  # world model: adapter frozen, planner and rewarder of ``init`` kept
    representation: str = "inherited"
    align_weight: float = 1.0
    candidate_sampling: str = "paper"  # rewarder: "paper" (top-1, 3 lowest, 3 random) or "served"
    stop_after: int | None = None  # save and stop at this step (continue with a rerun)
    data: str = "procedural"  # model.data.sources: procedural, navsim:ROOT
    split: str | None = None  # training split; None: the source's (train, navtrain)

    @property
    def train_split(self) -> str:
        return self.split or DEFAULT_TRAIN_SPLIT[as_spec(self.data).kind]

    def train_config(self) -> TrainConfig:
        return TrainConfig(
            steps=self.steps,
            batch_size=self.batch_size,
            lr=self.lr,
            warmup_steps=self.warmup_steps,
            checkpoint_every=self.checkpoint_every,
            log_every=self.log_every,
            seed=self.seed,
        )


def benchmark_anchors(options: PhaseOptions) -> np.ndarray:
    """The benchmark's 256 k-means anchors (``model.evaluation.anchors.train_anchors``, cached); for
    real data the k-means of its training split's experts (``model.data.sources.data_anchors``)."""
    if options.data != "procedural":
        return data_anchors(
            options.data,
            options.train_split,
            options.vocabulary_samples,
            get_config(options.preset).num_anchors,
            options.anchors_cache_dir,
        )
    return train_anchors(
        options.vocabulary_samples,
        get_config(options.preset).num_anchors,
        cache_dir=options.anchors_cache_dir,
    )


def _frames(options: PhaseOptions, context: DistributedContext, anchors: np.ndarray):
    size = get_config(options.preset).world_model_image_size
    if context.is_main:
        build_frame_cache(
            options.cache_dir,
            options.train_split,
            options.train_samples,
            size,
            anchors,
            options.workers,
            options.progress,
            data=options.data,
        )
    barrier(context)
    return build_frame_cache(
        options.cache_dir,
        options.train_split,
        options.train_samples,
        size,
        anchors,
        1,
        False,
        data=options.data,
    )


def _latents(options: PhaseOptions, context: DistributedContext, model, frames):
    if context.is_main:
        build_latent_cache(
            model, frames, options.cache_dir, options.future_samples, progress=options.progress
        )
    barrier(context)
    return build_latent_cache(model, frames, options.cache_dir, options.future_samples, progress=False)


def _train(objective, options: PhaseOptions, context: DistributedContext, name: str) -> dict:
    return train(
        objective,
        options.train_config(),
        options.run_dir,
        context,
        resume=options.resume,
        progress=options.progress,
        description=name,
        stop_after=options.stop_after,
    )


def _finish(options: PhaseOptions, context: DistributedContext, model, phase: str, summary: dict) -> dict:
    if context.is_main:
        save_model(model, options.out)
        record = {"phase": phase, "options": asdict(options), **summary}
        (Path(options.run_dir) / "summary.json").write_text(json.dumps(record, indent=2, default=str))
    barrier(context)
    return summary


def run_vae(options: PhaseOptions, context: DistributedContext) -> dict:
    """Fit the cpu preset's VAE on cached frames; writes a checkpoint whose VAE is trained."""
    if options.preset != "cpu":
        raise ValueError("train vae is for the 'cpu' preset; the paper preset uses CogVideoX's VAE, frozen")
    anchors = benchmark_anchors(options)
    frames = _frames(options, context, anchors)
    model = load_model(options.init, options.preset, options.seed, anchors)
    model.vae.requires_grad_(True)
    objective = VAEObjective(model.vae, frames, options.kl_weight, options.seed, options.crop)
    summary = _train(objective, options, context, "vae")
    model.vae.requires_grad_(False)
    model.vae.clear_padding_cache()
    return _finish(options, context, model, "vae", summary)


def _load_with_latents(options: PhaseOptions, context: DistributedContext):
    """The ``init`` model (checked against the benchmark vocabulary), the frame cache and its latents."""
    anchors = benchmark_anchors(options)
    model = load_model(options.init, options.preset, options.seed, anchors)
    check_vocabulary(model, anchors)
    frames = _frames(options, context, anchors)
    return model, frames, _latents(options, context, model, frames)


def run_world_model(options: PhaseOptions, context: DistributedContext) -> dict:
    """TA-DWM on latents of the (frozen) VAE of ``init``."""
    model, frames, latents = _load_with_latents(options, context)
    if options.trajectory_adaln:
        model.enable_trajectory_adaln()
    objective = WorldModelObjective(
        model,
        latents,
        frames,
        options.counterfactual_fraction,
        options.seed,
        train_adapter=not options.keep_planner,
    )
    summary = _train(objective, options, context, "world-model")
    if not options.keep_planner:
        # The planner starts from the trained encoders (its inherited copies; refreshed by the planner
        # phase too).
        model.planner.inherit(
            model.trajectory_encoder, model.world_model.patch_proj, model.world_model.condition_proj
        )
    return _finish(options, context, model, "world-model", summary)


def run_planner(options: PhaseOptions, context: DistributedContext) -> dict:
    """The planner with L_plan on frozen inherited (or re-initialised, trainable) encoders."""
    model, frames, latents = _load_with_latents(options, context)
    prepare_planner(model, options.representation, options.seed, options.reinit_planner)
    objective = PlannerObjective(model, latents, frames, options.representation)
    summary = _train(objective, options, context, "planner")
    return _finish(options, context, model, "planner", summary)


def run_rewarder(options: PhaseOptions, context: DistributedContext) -> dict:
    """The Future-aware Rewarder on candidates from the frozen planner of ``init``."""
    model, frames, latents = _load_with_latents(options, context)
    candidates_dir = Path(options.candidates_dir or Path(options.run_dir) / "candidates")
    if context.is_main:
        prepare_candidates(
            model,
            latents,
            frames,
            candidates_dir,
            count=options.rewarder_samples,
            seed=options.seed,
            workers=options.workers,
            progress=options.progress,
            sampling=options.candidate_sampling,
        )
    barrier(context)
    if options.reinit_rewarder:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(options.seed)
            model.rewarder.load_state_dict(FutureAwareRewarder(model.config).state_dict())
    objective = RewarderObjective(model, latents, candidates_dir, options.align_weight)
    summary = _train(objective, options, context, "rewarder")
    return _finish(options, context, model, "rewarder", summary)


RUNNERS = {"vae": run_vae, "world-model": run_world_model, "planner": run_planner, "rewarder": run_rewarder}


def run_phase(phase: str, options: PhaseOptions) -> dict:
    """Join torchrun's group if any, run one phase, leave the group."""
    context = setup(options.device)
    try:
        started = time.perf_counter()
        summary = RUNNERS[phase](options, context)
        summary["wall_seconds"] = time.perf_counter() - started
        return summary
    finally:
        teardown(context)


_DEFAULTS = phase_defaults()


@dataclass(frozen=True)
class CurriculumPlan:
    """Per-phase (steps, batch size, learning rate) of ``train all``; the defaults are the one table
    of per-phase defaults, :func:`model.training.schedule.phase_defaults`, which the CLI shows too."""

    vae: tuple[int, int, float] = _DEFAULTS["vae"]
    world_model: tuple[int, int, float] = _DEFAULTS["world-model"]
    planner: tuple[int, int, float] = _DEFAULTS["planner"]
    rewarder: tuple[int, int, float] = _DEFAULTS["rewarder"]
    planner_warmup: int = 50  # linear warm-up steps of the planner (the other phases use base.warmup_steps)


def run_curriculum(base: PhaseOptions, plan: CurriculumPlan, out: str, run_root: str) -> dict[str, dict]:
    """VAE -> world model -> planner -> rewarder, each phase's checkpoint the next one's init."""
    context = setup(base.device)
    results: dict[str, dict] = {}
    try:
        init = base.init
        steps = {
            "vae": plan.vae,
            "world-model": plan.world_model,
            "planner": plan.planner,
            "rewarder": plan.rewarder,
        }
        for phase in PHASES:
            if phase == "vae" and base.preset != "cpu":
                continue
            count, batch, lr = steps[phase]
            phase_out = out if phase == "rewarder" else str(Path(run_root) / phase / "checkpoint")
            warmup = plan.planner_warmup if phase == "planner" else base.warmup_steps
            options = replace(
                base,
                warmup_steps=warmup,
                init=init,
                out=phase_out,
                run_dir=str(Path(run_root) / phase),
                steps=count,
                batch_size=batch,
                lr=lr,
            )
            started = time.perf_counter()
            summary = RUNNERS[phase](options, context)
            summary["wall_seconds"] = time.perf_counter() - started
            results[phase] = summary
            init = phase_out
            if context.is_main:
                print(f"[{phase}] {json.dumps(summary, default=str)}", flush=True)
        return results
    finally:
        teardown(context)


def set_threads(threads: int | None) -> None:
    """torch intra-op threads for this process (default: 2 / local world size, at least 1)."""
    if threads is None:
        threads = max(1, 2 // int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    torch.set_num_threads(threads)
