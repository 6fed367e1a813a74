"""A tiny training workspace shared by the training tests: 6 train samples, a 2-step curriculum."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from model.training.curriculum import CurriculumPlan, PhaseOptions, run_curriculum
from model.vocabulary import TrajectoryVocabulary

TRAIN_SAMPLES = 6
VOCABULARY_SAMPLES = 4096


@dataclass(frozen=True)
class Workspace:
    root: Path
    options: PhaseOptions  # base options (tiny data); phases override out/run_dir/init
    checkpoints: dict[str, Path]
    summaries: dict[str, dict]


@pytest.fixture(scope="session")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    """Runs the whole curriculum once on 6 samples (VAE 1 step, the others 2 steps)."""
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("training")
    anchors_dir = root / "anchors"
    anchors_dir.mkdir()
    # The benchmark's k-means over 4096 train experts takes minutes; the tests seed its cache file
    # with the shipped kinematic vocabulary instead (same shape, same code path afterwards).
    np.save(
        anchors_dir / f"anchors_train{VOCABULARY_SAMPLES}_k256.npy",
        TrajectoryVocabulary.kinematic().anchors.astype(np.float64),
    )
    options = PhaseOptions(
        out="",
        run_dir="",
        cache_dir=str(root / "cache"),
        anchors_cache_dir=str(anchors_dir),
        train_samples=TRAIN_SAMPLES,
        vocabulary_samples=VOCABULARY_SAMPLES,
        workers=1,
        progress=False,
        log_every=1,
        crop=(16, 32),
        device="cpu",
    )
    plan = CurriculumPlan(
        vae=(1, 1, 1e-3), world_model=(2, 3, 5e-4), planner=(2, 3, 5e-4), rewarder=(2, 3, 3e-4)
    )
    out = root / "final"
    summaries = run_curriculum(replace(options, out=str(out)), plan, str(out), str(root / "runs"))
    checkpoints = {phase: root / "runs" / phase / "checkpoint" for phase in ("vae", "world-model", "planner")}
    checkpoints["rewarder"] = out
    return Workspace(root, options, checkpoints, summaries)


@pytest.fixture(scope="session")
def paper_mini(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    """The ``paper-mini`` curriculum once on 6 samples (world model, planner, rewarder: 2 steps each)
    with the paper's engine: bf16 autocast forced on (its rule would leave it off on a CPU without
    native bf16) and activation checkpointing of the DiT blocks (the preset's default)."""
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("paper-mini")
    anchors_dir = root / "anchors"
    anchors_dir.mkdir()
    np.save(
        anchors_dir / f"anchors_train{VOCABULARY_SAMPLES}_k256.npy",
        TrajectoryVocabulary.kinematic().anchors.astype(np.float64),
    )
    options = PhaseOptions(
        out="",
        run_dir="",
        preset="paper-mini",
        cache_dir=str(root / "cache"),
        anchors_cache_dir=str(anchors_dir),
        train_samples=TRAIN_SAMPLES,
        vocabulary_samples=VOCABULARY_SAMPLES,
        workers=1,
        progress=False,
        log_every=1,
        device="cpu",
        bf16=True,
    )
    schedules = CurriculumPlan.for_preset("paper-mini")
    plan = replace(
        schedules,
        world_model=schedules.world_model._replace(steps=2, batch_size=3),
        # Epoch-based as the paper's: 1 epoch of 6 rows at batch 3 is 2 steps.
        planner=schedules.planner._replace(epochs=1.0, warmup_epochs=0.5, batch_size=3),
        rewarder=schedules.rewarder._replace(epochs=1.0, batch_size=3),
    )
    out = root / "final"
    summaries = run_curriculum(replace(options, out=str(out)), plan, str(out), str(root / "runs"))
    checkpoints = {phase: root / "runs" / phase / "checkpoint" for phase in ("world-model", "planner")}
    checkpoints["rewarder"] = out
    return Workspace(root, options, checkpoints, summaries)
