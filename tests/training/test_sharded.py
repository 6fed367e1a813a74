"""The DiT's sharded data parallel (FSDP2) under torchrun with two gloo processes: the world-model
phase of ``paper-mini`` trains (bf16 autocast, activation checkpointing), each replica holds part of
the parameters, and a stopped run resumes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import torch

from model.worlddrive import WorldDrive


def _world_model_run(paper_mini, out, run_dir, *extra: str) -> dict:
    options = paper_mini.options
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "worlddrive.cli", "train", "world-model", "--preset", "paper-mini",
        "--out", str(out), "--run-dir", str(run_dir),
        "--cache-dir", options.cache_dir, "--anchors-cache-dir", options.anchors_cache_dir,
        "--train-samples", str(options.train_samples), "--workers", "1",
        "--steps", "2", "--batch-size", "2", "--log-every", "1", "--device", "cpu", "--no-progress",
        "--bf16", "on",
        *extra,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    summaries = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert len(summaries) == 1, done.stdout  # rank 0 reports
    return summaries[0]


def test_two_gloo_replicas_shard_the_dit_train_it_and_resume(paper_mini, tmp_path):
    summary = _world_model_run(paper_mini, tmp_path / "straight", tmp_path / "run_straight")
    assert summary["sharding"] == "fsdp" and summary["activation_checkpointing"] is True and summary["bf16"]
    losses, held = summary["replica_last_loss"], summary["replica_parameters"]
    assert len(losses) == 2 and all(torch.isfinite(torch.tensor(losses)))
    assert losses[0] != losses[1]  # each replica trained on its own rows
    fresh = WorldDrive.from_preset("paper-mini", seed=0)
    trainable = sum(
        p.numel()
        for name in ("adapter", "trajectory_encoder", "world_model")
        for p in getattr(fresh, name).parameters()
    )
    assert sum(held) == trainable and max(held) < trainable  # each replica holds a shard
    checksums = summary["replica_checksums"]
    assert checksums[0] == checksums[1]  # the gathered weights agree
    # Then the representation model (from the simulation one), sharded the same way.
    representation = summary["representation"]
    assert representation["sharding"] == "fsdp" and representation["reached"] == 2
    assert sum(representation["replica_parameters"]) == trainable
    assert representation["replica_checksums"][0] == representation["replica_checksums"][1]
    trained = WorldDrive.from_pretrained(tmp_path / "straight")
    assert trained.simulation is not None and fresh.simulation is not None
    for dit, start in (
        (trained.world_model, fresh.world_model),
        (trained.simulation.world_model, fresh.simulation.world_model),
    ):
        before, after = start.state_dict(), dit.state_dict()
        assert any(not torch.equal(before[k], after[k]) for k in before), "a sharded DiT did not move"
    # The planner inherited the trained encoders (from the gathered weights).
    torch.testing.assert_close(trained.planner.wm_proj.weight, trained.world_model.patch_proj.weight)

    first = _world_model_run(paper_mini, tmp_path / "resumed", tmp_path / "run_resumed", "--stop-after", "1")
    assert first["reached"] == 1 and "skipped" in first["representation"]
    second = _world_model_run(paper_mini, tmp_path / "resumed", tmp_path / "run_resumed")
    assert second["resumed_from"] == 1
    resumed = WorldDrive.from_pretrained(tmp_path / "resumed").state_dict()
    for key, value in trained.state_dict().items():
        torch.testing.assert_close(resumed[key], value, rtol=1e-5, atol=1e-6, msg=key)
