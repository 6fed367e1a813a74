"""The per-phase default schedules: one table per preset for the CLI and ``CurriculumPlan``, torch-free."""

from __future__ import annotations

import subprocess
import sys

import pytest

from model.training.cli import curriculum_plan, phase_options
from model.training.curriculum import CurriculumPlan, PhaseOptions
from model.training.schedule import (
    PAPER_SCHEDULE,
    PHASE_HELP,
    PHASES,
    PhaseDefaults,
    phase_defaults,
    training_runtime,
)
from model.training.trainer import TrainConfig, warmup_cosine
from worlddrive.cli import build_cli


def test_the_curriculum_and_the_cli_share_one_table():
    defaults = phase_defaults()
    assert tuple(defaults) == PHASES == tuple(PHASE_HELP)
    plan = CurriculumPlan()
    assert (plan.vae, plan.world_model, plan.planner, plan.rewarder) == tuple(defaults.values())
    parser = build_cli().parser
    for preset in ("cpu", "paper"):
        for phase, schedule in phase_defaults(preset).items():
            args = parser.parse_args(["train", phase, "--out", "o", "--run-dir", "r", "--preset", preset])
            options = phase_options(args, phase)
            assert (options.steps, options.batch_size, options.lr) == schedule[:3]
            assert (options.epochs, options.lr_schedule) == (schedule.epochs, schedule.lr_schedule)
        everything = curriculum_plan(parser.parse_args(["train", "all", "--preset", preset]))
        assert everything == CurriculumPlan.for_preset(preset)
    assert CurriculumPlan.for_preset("cpu") == CurriculumPlan()  # the cpu plan is the default one
    flags = ["--preset", "paper", "--cogvideox", "weights", "--steps", "7", "--bf16", "on"]
    flags += ["--sharding", "ddp"]
    args = parser.parse_args(["train", "world-model", "--out", "o", "--run-dir", "r", *flags])
    options = phase_options(args, "world-model")
    assert (options.cogvideox, options.steps, options.epochs) == ("weights", 7, None)
    assert (options.bf16, options.sharding, options.activation_checkpointing) == (True, "ddp", None)


def test_the_cpu_schedule_is_the_shipped_one():
    assert phase_defaults("cpu")["vae"] == PhaseDefaults(steps=2700, batch_size=2, lr=1e-3)
    assert phase_defaults("cpu")["planner"][:3] == (9000, 16, 1e-3)
    assert phase_defaults("cpu")["world-model"].lr_schedule == "cosine"
    phase_defaults()["vae"] = PhaseDefaults(1, 1, 1.0)  # a copy
    assert phase_defaults()["vae"].steps == 2700
    runtime = training_runtime("cpu")
    assert (runtime.bf16, runtime.activation_checkpointing, runtime.dit_sharding) == ("off", False, "ddp")


def test_the_paper_schedule_follows_the_paper():
    table = phase_defaults("paper")
    assert table == PAPER_SCHEDULE == phase_defaults("paper-mini")
    world, planner, rewarder = table["world-model"], table["planner"], table["rewarder"]
    assert (world.lr, world.lr_schedule) == (1e-4, "constant")
    assert (planner.lr, planner.lr_schedule, planner.epochs) == (6e-4, "cosine", 50.0)
    assert planner.warmup_epochs and planner.warmup_epochs > 0
    assert (rewarder.lr, rewarder.epochs) == (3e-4, 10.0)
    assert training_runtime("paper").dit_sharding == "fsdp"


def test_epochs_become_steps_for_the_rows_and_replicas():
    options = PhaseOptions(out="o", run_dir="r", preset="paper").with_schedule(PAPER_SCHEDULE["planner"])
    config = options.train_config(rows=1000, replicas=2)
    assert config.steps == 50 * 1000 // 64 + 1  # ceil(50 * 1000 / (32 * 2))
    assert config.warmup_steps == 157  # ceil(10 * 1000 / 64)
    with pytest.raises(ValueError, match="rows"):
        options.train_config()


def test_a_constant_schedule_holds_its_rate_after_the_warm_up():
    factor = warmup_cosine(
        TrainConfig(steps=100, batch_size=1, lr=1e-4, warmup_steps=10, lr_schedule="constant")
    )
    assert factor(0) == pytest.approx(0.1) and factor(50) == factor(99) == 1.0
    cosine = warmup_cosine(TrainConfig(steps=100, batch_size=1, lr=1e-4))
    assert cosine(99) < 0.02
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(steps=1, batch_size=1, lr=1.0, lr_schedule="linear")


def test_the_schedule_imports_without_torch():
    code = "import sys, model.training.schedule; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
