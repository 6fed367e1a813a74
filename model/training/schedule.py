"""The curriculum's phases and their default schedules, per preset.

Torch-free on purpose: ``worlddrive train ...`` builds its parsers (and shows these defaults in
``--help``) from this module without importing the training code, and
:class:`model.training.curriculum.CurriculumPlan` takes its defaults from the same table, so the
command line and the Python API cannot drift apart.

Two schedules:

- ``cpu``: the schedules that produced the shipped ``cpu`` checkpoint, each phase as one run (the
  shipped run itself resumed some phases with warm restarts; the training documentation records
  how). Fixed step counts, cosine decay, fp32, DDP.
- ``paper`` (and the ``paper-mini`` test configuration): the paper's and the authors' settings.

  * TA-DWM (world model): AdamW at a **constant 1e-4**, the paper's rate for both TA-DWM
    pre-training stages (supplementary, "Driving World Model Pretrain": "A constant learning rate of
    1e-4 is employed throughout both stages"). The authors' NAVSIM fine-tune script uses 3e-5
    (``scripts/training_wm/tadwm_training.sh``; MultiStepLR with milestones at 100k/150k/200k
    iterations, i.e. constant over its 100k iterations); pass ``--lr 3e-5`` to follow it. 100k
    iterations (``tadwm_training.sh``); batch 2 per replica: the paper's global batch 32 on 16
    A100s (Sec. 4.1, "Implementation details"; the authors' scripts run 1 per GPU under DeepSpeed
    ZeRO-2 in bf16, ``ta_dwm/utils/deepspeed_utils.py``).
  * Planner: peak **6e-4, cosine, 50 epochs** (supplementary, "Planner and Rewarder Training"),
    with 10 linear warm-up epochs as the authors' ``WarmupCosLR``
    (``navsim/agents/worlddrive/blocks/lr_scheduler.py``, ``get_coslr_optimizers`` in
    ``worlddrive_agent.py``), down to 1e-6; batch 32 per replica: the paper's 256 on 8 GPUs.
  * FAR (rewarder): **3e-4, 10 epochs** (supplementary), cosine without warm-up to 1e-6 and batch
    16 per replica as ``scripts/training/run_worldtraj_refiner.sh`` (2 nodes x 8 GPUs).

  Epoch-based phases turn epochs into steps at run time from the rows and the replicas
  (``ceil(epochs * rows / (batch * replicas))``). The VAE phase does not exist for ``paper`` (it uses
  CogVideoX-2B's VAE, frozen); its entry is the ``cpu`` one, never run.

:data:`TRAINING_RUNTIME` holds the other per-preset knobs: bf16 autocast, activation checkpointing
of the DiT blocks, and how the DiT is replicated under torchrun (``fsdp``: PyTorch FSDP2
``fully_shard``, each replica holding a shard of the DiT's parameters, gradients and optimiser state;
``ddp``: a full copy per replica).
"""

from __future__ import annotations

from typing import NamedTuple

# The four phases, in curriculum order (``train all`` runs them in this order).
PHASES: tuple[str, ...] = ("vae", "world-model", "planner", "rewarder")

PHASE_HELP: dict[str, str] = {
    "vae": "phase 0 (cpu preset): fit the small causal VAE on procedural frames, then freeze it",
    "world-model": "phase 1: TA-DWM diffusion loss on history latents + expert/counterfactual trajectories",
    "planner": "phase 2: planner with L_plan and PDM targets for all anchors, on inherited frozen encoders",
    "rewarder": "phase 3: Future-aware Rewarder (Bradley-Terry on true PDMS + L_align to the frozen TA-DiT)",
}


LR_SCHEDULES: tuple[str, ...] = ("cosine", "constant")
SHARDINGS: tuple[str, ...] = ("ddp", "fsdp")


class PhaseDefaults(NamedTuple):
    """One phase's default schedule: ``(steps, batch_size, lr)`` and how the rate moves."""

    steps: int  # optimiser steps (when ``epochs`` is None)
    batch_size: int  # rows per replica and step
    lr: float  # peak learning rate
    lr_schedule: str = "cosine"  # "cosine" (warm-up, then cosine to min_lr) or "constant" (after warm-up)
    warmup_steps: int = 0  # linear warm-up (when ``warmup_epochs`` is None)
    epochs: float | None = None  # when set: passes over the phase's rows, in place of ``steps``
    warmup_epochs: float | None = None  # when set: the warm-up in epochs, in place of ``warmup_steps``


class TrainingRuntime(NamedTuple):
    """A preset's training-engine defaults."""

    bf16: str  # "off", or "auto": bf16 autocast where bf16 is fast (CUDA, AMX / AVX512-BF16 CPUs)
    activation_checkpointing: bool  # recompute the DiT blocks' activations in the backward pass
    dit_sharding: str  # the world-model phase under torchrun: "fsdp" or "ddp" (other phases: ddp)


# The schedule the shipped ``cpu`` checkpoint was trained with.
CPU_SCHEDULE: dict[str, PhaseDefaults] = {
    "vae": PhaseDefaults(2700, 2, 1e-3),
    "world-model": PhaseDefaults(12000, 16, 1e-3),
    "planner": PhaseDefaults(9000, 16, 1e-3),
    "rewarder": PhaseDefaults(1200, 16, 1e-3),
}

# The paper's and the authors' schedules (sources in the module docstring).
PAPER_SCHEDULE: dict[str, PhaseDefaults] = {
    "vae": CPU_SCHEDULE["vae"],  # never run: the paper's VAE is CogVideoX-2B's, frozen
    "world-model": PhaseDefaults(100_000, 2, 1e-4, lr_schedule="constant"),
    "planner": PhaseDefaults(0, 32, 6e-4, epochs=50.0, warmup_epochs=10.0),
    "rewarder": PhaseDefaults(0, 16, 3e-4, epochs=10.0, warmup_epochs=0.0),
}

DEFAULT_SCHEDULE_PRESET = "cpu"
SCHEDULES: dict[str, dict[str, PhaseDefaults]] = {
    DEFAULT_SCHEDULE_PRESET: CPU_SCHEDULE,
    "paper": PAPER_SCHEDULE,
    "paper-mini": PAPER_SCHEDULE,
}

TRAINING_RUNTIME: dict[str, TrainingRuntime] = {
    "cpu": TrainingRuntime(bf16="off", activation_checkpointing=False, dit_sharding="ddp"),
    "paper": TrainingRuntime(bf16="auto", activation_checkpointing=True, dit_sharding="fsdp"),
    "paper-mini": TrainingRuntime(bf16="auto", activation_checkpointing=True, dit_sharding="fsdp"),
}


def phase_defaults(preset: str = DEFAULT_SCHEDULE_PRESET) -> dict[str, PhaseDefaults]:
    """Phase name -> :class:`PhaseDefaults` of ``preset`` (in :data:`PHASES` order).

    A preset without its own entry in :data:`SCHEDULES` gets the ``cpu`` schedule. The returned dict
    is a copy: changing it changes nothing here.
    """
    return dict(SCHEDULES.get(preset, SCHEDULES[DEFAULT_SCHEDULE_PRESET]))


def training_runtime(preset: str = DEFAULT_SCHEDULE_PRESET) -> TrainingRuntime:
    """bf16, activation checkpointing and DiT sharding defaults of ``preset`` (``cpu``'s if unknown)."""
    return TRAINING_RUNTIME.get(preset, TRAINING_RUNTIME[DEFAULT_SCHEDULE_PRESET])


def describe(defaults: PhaseDefaults) -> str:
    """A phase default for ``--help``: "9000 steps", "50 epochs (10 warm-up), cosine"."""
    length = f"{defaults.epochs:g} epochs" if defaults.epochs is not None else f"{defaults.steps} steps"
    warmup = defaults.warmup_epochs if defaults.epochs is not None else defaults.warmup_steps
    if warmup:
        length += f" ({warmup:g} warm-up)"
    return f"{length}, batch {defaults.batch_size}, lr {defaults.lr:g} {defaults.lr_schedule}"


__all__ = [
    "CPU_SCHEDULE",
    "LR_SCHEDULES",
    "PAPER_SCHEDULE",
    "PHASES",
    "PHASE_HELP",
    "SCHEDULES",
    "SHARDINGS",
    "TRAINING_RUNTIME",
    "PhaseDefaults",
    "TrainingRuntime",
    "describe",
    "phase_defaults",
    "training_runtime",
]
