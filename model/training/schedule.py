"""The curriculum's phases and their default schedules (steps, batch per replica, peak learning rate).

Torch-free on purpose: ``worlddrive train ...`` builds its parsers (and shows these defaults in
``--help``) from this module without importing the training code, and
:class:`model.training.curriculum.CurriculumPlan` takes its defaults from the same table, so the
command line and the Python API cannot drift apart.

Schedules are keyed by preset. Only ``cpu`` has its own today: the schedules that produced the
shipped ``cpu`` checkpoint, each phase as one run (the shipped run itself resumed some phases with
warm restarts; the training documentation records how). Every other preset falls back to it until
it gets an entry in :data:`SCHEDULES`.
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


class PhaseDefaults(NamedTuple):
    """One phase's default schedule; a tuple ``(steps, batch_size, lr)``."""

    steps: int  # optimiser steps
    batch_size: int  # rows per replica and step
    lr: float  # peak learning rate


# The schedule the shipped ``cpu`` checkpoint was trained with.
CPU_SCHEDULE: dict[str, PhaseDefaults] = {
    "vae": PhaseDefaults(2700, 2, 1e-3),
    "world-model": PhaseDefaults(12000, 16, 1e-3),
    "planner": PhaseDefaults(9000, 16, 1e-3),
    "rewarder": PhaseDefaults(1200, 16, 1e-3),
}

DEFAULT_SCHEDULE_PRESET = "cpu"
SCHEDULES: dict[str, dict[str, PhaseDefaults]] = {DEFAULT_SCHEDULE_PRESET: CPU_SCHEDULE}


def phase_defaults(preset: str = DEFAULT_SCHEDULE_PRESET) -> dict[str, PhaseDefaults]:
    """Phase name -> :class:`PhaseDefaults` of ``preset`` (in :data:`PHASES` order).

    A preset without its own entry in :data:`SCHEDULES` gets the ``cpu`` schedule, as every preset
    does today. The returned dict is a copy: changing it changes nothing here.
    """
    return dict(SCHEDULES.get(preset, SCHEDULES[DEFAULT_SCHEDULE_PRESET]))


__all__ = [
    "CPU_SCHEDULE",
    "PHASES",
    "PHASE_HELP",
    "SCHEDULES",
    "PhaseDefaults",
    "phase_defaults",
]
