"""The four phases as functions (what ``worlddrive train ...`` runs) and the whole curriculum.

Each phase reads a WorldDrive checkpoint directory (``init``; the VAE phase may start from a fresh
preset), trains inside ``run_dir`` (``state.pt``, ``metrics.csv``, ``tensorboard/``; resumable) and
writes a checkpoint directory ``out``. Shared inputs are built on demand and cached under
``cache_dir``: the frame cache (rendered frames, per-anchor PDM targets), the latent cache of the
current VAE, and the rewarder's candidates. Under torchrun only rank 0 builds caches and writes
checkpoints; every rank trains its slice of each batch.

Two image sizes: the world model (TA-DiT) and the rewarder's L_align targets work at the preset's
``world_model_image_size``, the planner (and the rewarder, which reads the planner's visual tokens)
at its ``planner_image_size``. The full frame cache and its latents are at the world-model size; a
second frame cache and its latents are at the planner size: history-only, or history and futures
(``contents="video"``) where the config has two world models. A preset whose two sizes are equal
(``cpu``) uses the one cache for both, exactly as before the split.

Two world models (``simulation_world_model``: the ``paper`` presets). The world-model phase first
trains the simulation model (``model.simulation``: adapter, trajectory encoder, TA-DiT) on the
world-size clips, then starts the representation model (``model.adapter``,
``model.trajectory_encoder``, ``model.world_model``, what the planner inherits) from it and
fine-tunes it for ``representation_steps`` on the planner-size clips (``RUN_DIR/representation``),
as the authors' planner-size TA-DWM is a longer run on the same recipe at 512x1024 (its checkpoint
``tvar_200000.pkl`` against the 256x512 one's ``tvar_100000.pkl``, reference notes 1.9). The
rewarder's L_align targets come from the simulation model
(:meth:`model.worlddrive.WorldDrive.world_model_targets_from_latents`, as at inference).

Schedules and the training engine (bf16 autocast, activation checkpointing of the DiT blocks, FSDP2
sharding of the DiT under torchrun) default per preset (:mod:`model.training.schedule`); a phase's
options override them.
"""

from __future__ import annotations

import json
import math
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
from model.training import sharding
from model.training.common import check_vocabulary, load_model, save_model
from model.training.distributed import DistributedContext, barrier, setup, teardown
from model.training.frame_cache import FrameCache, build_frame_cache
from model.training.latent_cache import LatentCache, build_latent_cache
from model.training.planner_phase import PlannerObjective, prepare_planner
from model.training.rewarder_phase import RewarderObjective, prepare_candidates
from model.training.schedule import PHASES, PhaseDefaults, phase_defaults, training_runtime
from model.training.trainer import Objective, TrainConfig, train
from model.training.vae_phase import VAEObjective
from model.training.world_model_phase import WorldModelObjective, init_representation
from model.worlddrive import WorldDrive, fast_bf16


@dataclass(frozen=True)
class PhaseOptions:
    """Everything one phase needs; the CLI fills it from its arguments."""

    out: str
    run_dir: str
    init: str | None = None
    cogvideox: str | None = None  # a fresh model's VAE and DiT from this CogVideoX-2B directory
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
    # Two world models: fine-tuning steps of the representation model after it starts from the
    # trained simulation model (0: the copy only); None: the world-model phase's steps.
    representation_steps: int | None = None
    representation: str = "inherited"
    align_weight: float = 1.0
    candidate_sampling: str = "paper"  # rewarder: "paper" (top-1, 3 lowest, 3 random) or "served"
    stop_after: int | None = None  # save and stop at this step (continue with a rerun)
    data: str = "procedural"  # model.data.sources: procedural, navsim:ROOT
    split: str | None = None  # training split; None: the source's (train, navtrain)
    # Schedule and engine (defaults per preset: model.training.schedule).
    lr_schedule: str = "cosine"  # "cosine" or "constant"
    epochs: float | None = None  # when set, replaces ``steps``: passes over the phase's rows
    warmup_epochs: float | None = None  # when set, replaces ``warmup_steps``
    bf16: bool | None = None  # bf16 autocast; None: the preset's (TRAINING_RUNTIME) on this device
    activation_checkpointing: bool | None = None  # DiT blocks; None: the preset's
    sharding: str | None = None  # world-model phase under torchrun: ddp or fsdp; None: the preset's

    @property
    def train_split(self) -> str:
        return self.split or DEFAULT_TRAIN_SPLIT[as_spec(self.data).kind]

    def with_schedule(self, defaults: PhaseDefaults) -> PhaseOptions:
        """These options with a phase's schedule (steps or epochs, batch, lr, warm-up, decay)."""
        return replace(
            self,
            steps=defaults.steps,
            batch_size=defaults.batch_size,
            lr=defaults.lr,
            lr_schedule=defaults.lr_schedule,
            warmup_steps=defaults.warmup_steps,
            epochs=defaults.epochs,
            warmup_epochs=defaults.warmup_epochs if defaults.epochs is not None else None,
        )

    def use_bf16(self, device: torch.device) -> bool:
        """bf16 autocast for this run: the option, else the preset's rule (``auto``: where
        :func:`model.worlddrive.fast_bf16` holds)."""
        if self.bf16 is not None:
            return self.bf16
        return training_runtime(self.preset).bf16 == "auto" and fast_bf16(device)

    def train_config(
        self, rows: int | None = None, replicas: int = 1, sharding: str = "ddp", bf16: bool = False
    ) -> TrainConfig:
        """The trainer's settings; epochs (if set) become steps for ``rows`` rows and ``replicas``."""
        steps, warmup = self.steps, self.warmup_steps
        if self.epochs is not None or self.warmup_epochs is not None:
            if rows is None:
                raise ValueError("epoch-based schedules need the number of rows")
            per_epoch = rows / (self.batch_size * replicas)
            if self.epochs is not None:
                steps = max(1, math.ceil(self.epochs * per_epoch))
            if self.warmup_epochs is not None:
                warmup = math.ceil(self.warmup_epochs * per_epoch)
        return TrainConfig(
            steps=steps,
            batch_size=self.batch_size,
            lr=self.lr,
            warmup_steps=warmup,
            checkpoint_every=self.checkpoint_every,
            log_every=self.log_every,
            seed=self.seed,
            lr_schedule=self.lr_schedule,
            bf16=bf16,
            sharding=sharding,
        )


@dataclass(frozen=True)
class PhaseInputs:
    """What a phase reads: the full frame cache and its latents at the world-model size, and the
    history latents at the planner size (the same object when the two sizes are equal)."""

    frames: FrameCache
    latents: LatentCache
    planner_latents: LatentCache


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


def _frames(
    options: PhaseOptions,
    context: DistributedContext,
    anchors: np.ndarray,
    size: tuple[int, int] | None = None,
    contents: str = "full",
) -> FrameCache:
    """The frame cache at ``size`` (default: the world-model size); rank 0 builds it."""
    size = get_config(options.preset).world_model_image_size if size is None else size

    def build(workers: int, progress: bool) -> FrameCache:
        return build_frame_cache(
            options.cache_dir,
            options.train_split,
            options.train_samples,
            size,
            anchors,
            workers,
            progress,
            data=options.data,
            contents=contents,
        )

    if context.is_main:
        build(options.workers, options.progress)
    barrier(context)
    return build(1, False)


def _latents(options: PhaseOptions, context: DistributedContext, model, frames) -> LatentCache:
    if context.is_main:
        build_latent_cache(
            model, frames, options.cache_dir, options.future_samples, progress=options.progress
        )
    barrier(context)
    return build_latent_cache(model, frames, options.cache_dir, options.future_samples, progress=False)


def _train(
    objective: Objective,
    options: PhaseOptions,
    context: DistributedContext,
    name: str,
    sharding_mode: str = "ddp",
) -> dict:
    config = options.train_config(
        objective.dataset_size, context.world_size, sharding_mode, options.use_bf16(context.device)
    )
    return train(
        objective,
        config,
        options.run_dir,
        context,
        resume=options.resume,
        progress=options.progress,
        description=name,
        stop_after=options.stop_after,
    )


def _unsharded(model: WorldDrive, objective: Objective) -> WorldDrive:
    """``model`` itself, or, when FSDP sharded ``objective`` (part of it), a plain copy of the model
    with the full weights gathered (every replica calls it; every replica gets the copy)."""
    if not sharding.is_sharded(objective):
        return model
    state = {
        name: value for name, value in model.state_dict().items() if not sharding.is_sharded_tensor(value)
    }
    prefix = getattr(objective, "state_prefix", "")  # where the objective's keys sit in the model's
    state.update({prefix + name: value for name, value in sharding.gathered_state(objective).items()})
    with torch.device("meta"):
        plain = WorldDrive(model.config, model.vocabulary)
    plain.to_empty(device="cpu")
    plain.load_state_dict(state, strict=True)
    persistent = set(state)
    originals = dict(model.named_buffers())
    for name, buffer in plain.named_buffers():  # non-persistent buffers: recomputed constants
        if name not in persistent:
            buffer.copy_(sharding.full_tensor(originals[name]).cpu())
    plain.release = dict(model.release)
    plain.set_autocast(model.vae_bf16, model.network_bf16)
    return plain.eval()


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


def _load_with_latents(options: PhaseOptions, context: DistributedContext) -> tuple[WorldDrive, PhaseInputs]:
    """The ``init`` model (checked against the benchmark vocabulary) and the phase's caches. The
    planner-size cache holds futures too where the config has two world models (the representation
    model trains on them; every phase opens the same cache)."""
    anchors = benchmark_anchors(options)
    model = load_model(options.init, options.preset, options.seed, anchors, options.cogvideox)
    check_vocabulary(model, anchors)
    model.to(context.device)  # the latents and the rewarder's targets are computed on the device
    frames = _frames(options, context, anchors)
    latents = _latents(options, context, model, frames)
    planner_latents = latents
    if model.planner_image_size != model.world_model_image_size:
        contents = "video" if model.simulation is not None else "history"
        planner_frames = _frames(options, context, anchors, model.planner_image_size, contents=contents)
        planner_latents = _latents(options, context, model, planner_frames)
    return model, PhaseInputs(frames, latents, planner_latents)


def run_world_model(options: PhaseOptions, context: DistributedContext) -> dict:
    """TA-DWM on latents of the (frozen) VAE of ``init``, at the world-model size; with two world
    models the simulation model there, then the representation model at the planner size."""
    model, inputs = _load_with_latents(options, context)
    if options.trajectory_adaln:
        model.enable_trajectory_adaln()
    runtime = training_runtime(options.preset)
    checkpointing = (
        runtime.activation_checkpointing
        if options.activation_checkpointing is None
        else options.activation_checkpointing
    )
    mode = runtime.dit_sharding if options.sharding is None else options.sharding
    two = model.simulation is not None
    # With --keep-planner the rewarder of ``init`` stays; it reads the simulation model's trajectory
    # encoder where rewarder_candidate_encoder says so, which then stays frozen too.
    keep_encoder = (
        options.keep_planner
        and model.simulation is not None
        and model.candidate_encoder is model.simulation.trajectory_encoder
    )
    objective = WorldModelObjective(
        model,
        inputs.latents,
        inputs.frames,
        options.counterfactual_fraction,
        options.seed,
        train_adapter=not options.keep_planner,
        activation_checkpointing=checkpointing,
        parts="simulation" if two else "representation",
        train_trajectory_encoder=not keep_encoder,
    )
    summary = _train(objective, options, context, "world-model", mode)
    summary["activation_checkpointing"] = checkpointing
    objective.release()
    model = _unsharded(model, objective)
    if two and not options.keep_planner:
        if summary["reached"] < summary["steps"]:  # stopped early (--stop-after): a rerun continues
            summary["representation"] = {"skipped": "the simulation model's run is not finished"}
        else:
            model, summary["representation"] = _train_representation(
                model, inputs, options, context, checkpointing, mode
            )
    if not options.keep_planner:
        # The planner starts from the trained encoders (its inherited copies; refreshed by the planner
        # phase too).
        model.planner.inherit(
            model.trajectory_encoder, model.world_model.patch_proj, model.world_model.condition_proj
        )
    return _finish(options, context, model, "world-model", summary)


def _train_representation(
    model: WorldDrive,
    inputs: PhaseInputs,
    options: PhaseOptions,
    context: DistributedContext,
    checkpointing: bool,
    mode: str,
) -> tuple[WorldDrive, dict]:
    """The representation model from the trained simulation model, then ``representation_steps``
    of L_world on the planner-size clips (in ``run_dir/representation``)."""
    init_representation(model)
    steps = options.steps if options.representation_steps is None else options.representation_steps
    summary: dict = {"steps": steps, "initialised_from": "simulation"}
    if steps == 0:
        return model, summary
    objective = WorldModelObjective(
        model,
        inputs.planner_latents,
        inputs.frames,
        options.counterfactual_fraction,
        options.seed,
        activation_checkpointing=checkpointing,
        parts="representation",
    )
    run = replace(
        options,
        steps=steps,
        epochs=None,
        warmup_epochs=None,
        run_dir=str(Path(options.run_dir) / "representation"),
    )
    summary.update(_train(objective, run, context, "world-model (representation)", mode))
    objective.release()
    return _unsharded(model, objective), summary


def run_planner(options: PhaseOptions, context: DistributedContext) -> dict:
    """The planner with L_plan on frozen inherited (or re-initialised, trainable) encoders."""
    model, inputs = _load_with_latents(options, context)
    prepare_planner(model, options.representation, options.seed, options.reinit_planner)
    objective = PlannerObjective(model, inputs.planner_latents, inputs.frames, options.representation)
    summary = _train(objective, options, context, "planner")
    return _finish(options, context, model, "planner", summary)


def run_rewarder(options: PhaseOptions, context: DistributedContext) -> dict:
    """The Future-aware Rewarder on candidates from the frozen planner of ``init``."""
    model, inputs = _load_with_latents(options, context)
    candidates_dir = Path(options.candidates_dir or Path(options.run_dir) / "candidates")
    if context.is_main:
        prepare_candidates(
            model,
            inputs.latents,
            inputs.frames,
            candidates_dir,
            count=options.rewarder_samples,
            seed=options.seed,
            workers=options.workers,
            progress=options.progress,
            sampling=options.candidate_sampling,
            planner_latents=inputs.planner_latents,
        )
    barrier(context)
    if options.reinit_rewarder:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(options.seed)
            model.rewarder.load_state_dict(FutureAwareRewarder(model.config).state_dict())
    objective = RewarderObjective(model, inputs.planner_latents, candidates_dir, options.align_weight)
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


def _as_defaults(value: PhaseDefaults | tuple) -> PhaseDefaults:
    return value if isinstance(value, PhaseDefaults) else PhaseDefaults(*value)


@dataclass(frozen=True)
class CurriculumPlan:
    """Per-phase schedules of ``train all`` (:class:`model.training.schedule.PhaseDefaults`, or
    ``(steps, batch size, lr)`` tuples); the defaults are the ``cpu`` preset's entries of the one
    table of per-phase defaults, :func:`model.training.schedule.phase_defaults`, which the CLI shows
    too (:meth:`for_preset` takes another preset's)."""

    vae: PhaseDefaults = phase_defaults()["vae"]
    world_model: PhaseDefaults = phase_defaults()["world-model"]
    planner: PhaseDefaults = phase_defaults()["planner"]
    rewarder: PhaseDefaults = phase_defaults()["rewarder"]
    # Linear warm-up steps of the planner; None: the planner schedule's own warm-up. (The other
    # phases use their schedule's warm-up, or base.warmup_steps when it has none.)
    planner_warmup: int | None = 50

    def __post_init__(self) -> None:
        for name in ("vae", "world_model", "planner", "rewarder"):
            object.__setattr__(self, name, _as_defaults(getattr(self, name)))

    @classmethod
    def for_preset(cls, preset: str) -> CurriculumPlan:
        """The preset's schedules; ``cpu`` keeps its 50-step planner warm-up of ``train all``."""
        table = phase_defaults(preset)
        return cls(
            vae=table["vae"],
            world_model=table["world-model"],
            planner=table["planner"],
            rewarder=table["rewarder"],
            planner_warmup=50 if preset == "cpu" else None,
        )

    def schedule(self, phase: str) -> PhaseDefaults:
        return getattr(self, phase.replace("-", "_"))


def run_curriculum(base: PhaseOptions, plan: CurriculumPlan, out: str, run_root: str) -> dict[str, dict]:
    """VAE (``cpu`` only) -> world model -> planner -> rewarder, each phase's checkpoint the next
    one's init."""
    context = setup(base.device)
    results: dict[str, dict] = {}
    try:
        init = base.init
        for phase in PHASES:
            if phase == "vae" and base.preset != "cpu":
                continue
            schedule = plan.schedule(phase)
            phase_out = out if phase == "rewarder" else str(Path(run_root) / phase / "checkpoint")
            options = replace(
                base.with_schedule(schedule),
                init=init,
                cogvideox=base.cogvideox if init is None else None,
                out=phase_out,
                run_dir=str(Path(run_root) / phase),
            )
            if phase == "planner" and plan.planner_warmup is not None:
                options = replace(options, warmup_steps=plan.planner_warmup, warmup_epochs=None)
            elif not schedule.warmup_steps and schedule.warmup_epochs is None:
                options = replace(options, warmup_steps=base.warmup_steps)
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
