"""Batch sharding, candidate choice and the train commands' parsing on tiny inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.training.distributed import DistributedContext
from model.training.rewarder_phase import NUM_CANDIDATES, choose_candidates
from model.training.trainer import batch_indices


def _context(rank: int, world: int) -> DistributedContext:
    return DistributedContext(rank, world, rank, torch.device("cpu"))


def test_replicas_draw_disjoint_rows_covering_each_epoch():
    size, batch = 12, 3  # 2 replicas x 3 rows: an epoch is 2 steps
    seen = []
    for step in range(4):
        rows = [batch_indices(size, step, batch, _context(r, 2), seed=3) for r in range(2)]
        assert not set(rows[0]) & set(rows[1])
        seen += [*rows[0], *rows[1]]
    assert sorted(seen[:12]) == list(range(12)) and sorted(seen[12:]) == list(range(12))
    assert seen[:12] != seen[12:]  # a new permutation each epoch
    again = batch_indices(size, 4, batch, _context(1, 2), seed=3)
    assert list(again) == list(batch_indices(size, 4, batch, _context(1, 2), seed=3))


def test_candidates_are_top1_three_lowest_and_three_others():
    pdms = np.array([0.9, 0.1, 0.95, 0.2, 0.8, 0.3, 0.7, 0.6, 0.99, 0.5, 0.4, 0.65, 0.85, 0.75, 0.55, 0.45])
    chosen = choose_candidates(pdms, np.random.default_rng(0))
    assert len(chosen) == NUM_CANDIDATES == len(set(chosen))
    assert chosen[0] == 0
    assert set(chosen[1:4]) == {1, 3, 5}
    assert not set(chosen[4:]) & {0, 1, 3, 5}


def test_served_candidates_are_the_served_top5_and_the_two_lowest_of_the_rest():
    pdms = np.array([0.9, 0.1, 0.95, 0.2, 0.8, 0.3, 0.7, 0.6, 0.99, 0.5, 0.4, 0.65, 0.85, 0.75, 0.55, 0.45])
    chosen = choose_candidates(pdms, np.random.default_rng(0), sampling="served")
    assert list(chosen) == [0, 1, 2, 3, 4, 5, 10]  # rows 1 and 3 are lower but already in the top-5
    assert len(chosen) == NUM_CANDIDATES
    with pytest.raises(ValueError, match="sampling"):
        choose_candidates(pdms, np.random.default_rng(0), sampling="top5")


def test_cli_registers_the_train_commands(capsys):
    from worlddrive.cli import build_cli

    parser = build_cli().parser
    args = parser.parse_args(
        ["train", "planner", "--out", "o", "--run-dir", "r", "--representation", "scratch"]
    )
    from model.training.cli import phase_options

    assert args.representation == "scratch" and args.steps is None  # the preset's schedule
    assert phase_options(args, "planner").steps > 0
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "vae", "--out", "o", "--run-dir", "r", "--crop", "bad"])
    assert "HxW" in capsys.readouterr().err


def test_the_world_model_objective_trains_the_parts_it_is_given():
    from model.training.world_model_phase import WorldModelObjective, init_representation
    from model.worlddrive import WorldDrive

    model = WorldDrive.from_preset("paper-mini", seed=0)
    assert model.simulation is not None

    class Latents:  # the objective reads only the row count up front
        future_count = 0

    objective = WorldModelObjective(model, Latents(), None, parts="simulation")  # type: ignore[arg-type]
    assert objective.state_prefix == "simulation."
    assert objective.world_model is model.simulation.world_model
    assert objective.adapter is model.simulation.adapter
    model_state = model.state_dict()
    for name, value in objective.state_dict().items():
        assert torch.equal(model_state["simulation." + name], value), name
    with pytest.raises(ValueError, match="parts"):
        WorldModelObjective(model, Latents(), None, parts="planner")  # type: ignore[arg-type]
    # The representation model starts as a copy of the simulation model (same shapes, both sizes).
    assert not torch.equal(
        model.world_model.transformer.proj_out.weight,
        model.simulation.world_model.transformer.proj_out.weight,
    )
    init_representation(model)
    for part in ("adapter", "trajectory_encoder", "world_model"):
        mine, theirs = getattr(model, part).state_dict(), getattr(model.simulation, part).state_dict()
        assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine), part
    cpu = WorldDrive.from_preset("cpu", seed=0)
    with pytest.raises(ValueError, match="simulation_world_model"):
        init_representation(cpu)
    with pytest.raises(ValueError, match="simulation_world_model"):
        WorldModelObjective(cpu, Latents(), None, parts="simulation")  # type: ignore[arg-type]
