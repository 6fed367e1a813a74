"""scripts/reproduce-cpu-checkpoint.sh runs its whole sequence of train commands (at a smoke scale)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
SCRIPT = ROOT / "scripts" / "reproduce-cpu-checkpoint.sh"


@pytest.mark.slow
def test_the_reproduction_script_runs_every_step_to_a_loadable_checkpoint(tmp_path: Path) -> None:
    runs, out = tmp_path / "runs", tmp_path / "final"
    env = {
        **os.environ,
        "RUNS": str(runs),
        "WORLDDRIVE": str(Path(sys.executable).parent / "worlddrive"),
        "THREADS": "1",
        "WORKERS": "1",
        "TRAIN_SAMPLES": "8",
        "STEPS_DIVISOR": "100000",  # one step per command
        "EXTRA": "--vocabulary-samples 300 --rewarder-samples 8 --future-samples 8",
    }
    result = subprocess.run(
        ["bash", str(SCRIPT), str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900
    )
    assert result.returncode == 0, result.stderr[-3000:] + result.stdout[-3000:]
    phases = sorted(path.name for path in runs.iterdir() if (path / "checkpoint" / "config.json").is_file())
    assert phases == sorted(
        [f"vae-{i}" for i in (1, 2, 3)]
        + [f"world-model-{i}" for i in range(1, 7)]
        + [f"planner-{i}" for i in (1, 2, 3)]
        + ["rewarder-candidates", "rewarder"]
    )
    # The shipped rewarder reuses the candidates that the seed-0 run prepared.
    assert (runs / "rewarder-candidates" / "candidates" / "candidates.json").is_file()
    assert not (runs / "rewarder" / "candidates").exists()
    header = json.loads((out / "config.json").read_text())
    assert header["preset"] == "cpu" and header["config"]["dit_trajectory_adaln"] is True

    from model.worlddrive import WorldDrive

    WorldDrive.from_pretrained(out)
