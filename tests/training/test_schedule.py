"""The per-phase default schedules: one table for the CLI and ``CurriculumPlan``, torch-free."""

from __future__ import annotations

import subprocess
import sys

from model.training.curriculum import CurriculumPlan
from model.training.schedule import PHASE_HELP, PHASES, PhaseDefaults, phase_defaults
from worlddrive.cli import build_cli


def test_the_curriculum_and_the_cli_share_one_table():
    defaults = phase_defaults()
    assert tuple(defaults) == PHASES == tuple(PHASE_HELP)
    plan = CurriculumPlan()
    assert (plan.vae, plan.world_model, plan.planner, plan.rewarder) == tuple(defaults.values())
    parser = build_cli().parser
    for phase, (steps, batch, lr) in defaults.items():
        args = parser.parse_args(["train", phase, "--out", "o", "--run-dir", "r"])
        assert (args.steps, args.batch_size, args.lr) == (steps, batch, lr)
    everything = parser.parse_args(["train", "all"])
    assert (everything.world_model_steps, everything.world_model_batch) == defaults["world-model"][:2]


def test_every_preset_uses_the_cpu_schedule_until_it_has_its_own():
    assert phase_defaults("paper") == phase_defaults("cpu")
    assert phase_defaults("cpu")["vae"] == PhaseDefaults(steps=2700, batch_size=2, lr=1e-3)
    phase_defaults()["vae"] = PhaseDefaults(1, 1, 1.0)  # a copy
    assert phase_defaults()["vae"].steps == 2700


def test_the_schedule_imports_without_torch():
    code = "import sys, model.training.schedule; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
