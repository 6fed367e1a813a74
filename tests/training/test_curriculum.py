"""The four phases on tiny data: each trains what it should and leaves the rest alone."""

from __future__ import annotations

import csv
from dataclasses import replace

import numpy as np
import torch

from model.training.curriculum import run_phase
from model.training.trainer import STATE_FILE
from model.worlddrive import WorldDrive


def _state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _short_run(workspace, tmp_path, init: str, **knobs):
    """Options for a 2-step run from checkpoint ``init`` into ``tmp_path`` (out/, run/)."""
    return replace(
        workspace.options,
        init=str(workspace.checkpoints[init]),
        out=str(tmp_path / "out"),
        run_dir=str(tmp_path / "run"),
        steps=2,
        batch_size=3,
        lr=1e-2,
        **knobs,
    )


def test_each_phase_trains_its_parts_and_freezes_the_rest(workspace):
    fresh = WorldDrive.from_preset("cpu", seed=0)
    vae, world, planner, final = (
        WorldDrive.from_pretrained(workspace.checkpoints[p])
        for p in ("vae", "world-model", "planner", "rewarder")
    )
    # Phase 0 changed the VAE only.
    assert not _equal(_state(vae.vae), _state(fresh.vae))
    assert _equal(_state(vae.world_model), _state(fresh.world_model))
    # Phase 1 trained adapter, trajectory encoder and DiT on the frozen VAE.
    assert _equal(_state(world.vae), _state(vae.vae))
    for name in ("adapter", "trajectory_encoder", "world_model"):
        assert not _equal(_state(getattr(world, name)), _state(getattr(vae, name))), name
    # Phase 2: planner trained; its inherited parts equal the world model's and stayed frozen.
    assert _equal(_state(planner.planner.trajectory_encoder), _state(world.trajectory_encoder))
    assert _equal(_state(planner.planner.wm_proj), _state(world.world_model.patch_proj))
    assert _equal(_state(planner.adapter), _state(world.adapter))
    assert not _equal(_state(planner.planner.decoder), _state(world.planner.decoder))
    # Phase 3: only the rewarder moved.
    assert _equal(_state(final.planner), _state(planner.planner))
    assert _equal(_state(final.world_model), _state(planner.world_model))
    assert not _equal(_state(final.rewarder), _state(planner.rewarder))
    # ... including its candidate-token standardisation, fitted on the training candidates.
    assert not torch.equal(final.rewarder.candidate_mean, torch.zeros_like(final.rewarder.candidate_mean))
    assert bool((final.rewarder.candidate_std > 0).all())
    # Every phase logged every step.
    for phase in ("vae", "world-model", "planner", "rewarder"):
        with (workspace.root / "runs" / phase / "metrics.csv").open() as handle:
            rows = list(csv.DictReader(handle))
        assert [int(r["step"]) for r in rows] == list(range(1, workspace.summaries[phase]["steps"] + 1))
        assert all(np.isfinite(float(r["loss"])) for r in rows)


def test_interrupted_run_resumes_to_the_same_weights(workspace, tmp_path):
    base = replace(workspace.options, init=str(workspace.checkpoints["world-model"]), steps=4, batch_size=3)
    straight = replace(base, out=str(tmp_path / "straight"), run_dir=str(tmp_path / "run_straight"))
    run_phase("planner", straight)
    resumed = replace(
        base, out=str(tmp_path / "resumed"), run_dir=str(tmp_path / "run_resumed"), stop_after=2
    )
    first = run_phase("planner", resumed)
    assert first["reached"] == 2 and (tmp_path / "run_resumed" / STATE_FILE).is_file()
    second = run_phase("planner", replace(resumed, stop_after=None))
    assert second["resumed_from"] == 2
    a = WorldDrive.from_pretrained(tmp_path / "straight").planner.state_dict()
    b = WorldDrive.from_pretrained(tmp_path / "resumed").planner.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=key)
    with (tmp_path / "run_resumed" / "metrics.csv").open() as handle:
        assert [int(r["step"]) for r in csv.DictReader(handle)] == [1, 2, 3, 4]


def test_finetune_trains_the_inherited_copies_and_reinit_starts_a_fresh_planner(workspace, tmp_path):
    from model.planner import MultiModalPlanner
    from model.training.planner_phase import prepare_planner

    init = WorldDrive.from_pretrained(workspace.checkpoints["planner"])  # holds a trained planner
    model = WorldDrive.from_pretrained(workspace.checkpoints["planner"])
    prepare_planner(model, "finetune", seed=5, reinit=True)
    torch.manual_seed(5)
    fresh = MultiModalPlanner(init.config, init.planner.anchors.clone())
    # A fresh draw of seed 5 with the world model's encoders copied in.
    assert _equal(_state(model.planner.decoder), _state(fresh.decoder))
    assert not _equal(_state(model.planner.decoder), _state(init.planner.decoder))
    assert _equal(_state(model.planner.trajectory_encoder), _state(init.trajectory_encoder))
    options = _short_run(
        workspace, tmp_path, "planner", representation="finetune", reinit_planner=True, seed=5
    )
    run_phase("planner", options)
    tuned = WorldDrive.from_pretrained(tmp_path / "out")
    # finetune: the inherited copies moved; the shared adapter and the world model's originals did not.
    assert not _equal(_state(tuned.planner.trajectory_encoder), _state(init.trajectory_encoder))
    assert not _equal(_state(tuned.planner.wm_proj), _state(init.world_model.patch_proj))
    assert _equal(_state(tuned.adapter), _state(init.adapter))
    assert _equal(_state(tuned.trajectory_encoder), _state(init.trajectory_encoder))


def test_keep_planner_trains_the_world_model_and_leaves_what_the_planner_reads(workspace, tmp_path):
    init = WorldDrive.from_pretrained(workspace.checkpoints["rewarder"])  # trained planner + rewarder
    run_phase("world-model", _short_run(workspace, tmp_path, "rewarder", keep_planner=True))
    kept = WorldDrive.from_pretrained(tmp_path / "out")
    for name in ("trajectory_encoder", "world_model"):
        assert not _equal(_state(getattr(kept, name)), _state(getattr(init, name))), name
    # The adapter (read by the planner), the planner with its inherited copies and the rewarder:
    # bit for bit those of the init checkpoint, so its planning results still hold.
    for name in ("vae", "adapter", "planner", "rewarder"):
        assert _equal(_state(getattr(kept, name)), _state(getattr(init, name))), name
