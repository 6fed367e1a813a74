"""Two CPU replicas under torchrun (gloo): different data, identical weights after every step."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from model.worlddrive import WorldDrive


def test_two_gloo_replicas_stay_identical(workspace, tmp_path):
    options = workspace.options
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "worlddrive.cli", "train", "planner",
        "--init", str(workspace.checkpoints["world-model"]),
        "--out", str(tmp_path / "ddp"), "--run-dir", str(tmp_path / "run_ddp"),
        "--cache-dir", options.cache_dir, "--anchors-cache-dir", options.anchors_cache_dir,
        "--train-samples", str(options.train_samples), "--workers", "1",
        "--steps", "3", "--batch-size", "2", "--log-every", "1", "--device", "cpu", "--no-progress",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    summaries = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert summaries, done.stdout
    summary = summaries[0]
    checksums, losses = summary["replica_checksums"], summary["replica_last_loss"]
    assert len(checksums) == 2 and len(losses) == 2
    assert checksums[0] == checksums[1]  # gradients were averaged: bitwise-equal replicas
    assert losses[0] != losses[1]  # ... although each replica trained on its own rows
    before = WorldDrive.from_pretrained(workspace.checkpoints["world-model"]).planner.decoder.state_dict()
    after = WorldDrive.from_pretrained(tmp_path / "ddp").planner.decoder.state_dict()
    assert any((before[k] != after[k]).any() for k in before)
