"""The paper's training path on the ``paper-mini`` preset: two image sizes, the paper's schedules,
bf16 autocast and activation checkpointing, the whole curriculum for a few steps."""

from __future__ import annotations

import csv
import json

import numpy as np
import torch

from model.presets import get_config
from model.worlddrive import WorldDrive


def _state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_the_planner_and_the_world_model_read_latents_at_their_own_sizes(paper_mini):
    config = get_config("paper-mini")
    assert config.planner_image_size == (
        2 * config.world_model_image_size[0],
        2 * config.world_model_image_size[1],
    )
    assert config.planner_decoder.layers == 8
    histories = {}
    for meta in (paper_mini.root / "cache").glob("*-vae*/meta.json"):
        latents = np.load(meta.parent / "history.npy", mmap_mode="r")
        histories[tuple(latents.shape[-2:])] = json.loads(meta.read_text())["future_count"]
    planner_h, planner_w = config.planner_latent_size
    world_h, world_w = config.world_model_latent_size
    # Futures at both sizes: the simulation model trains at the world-model size, the representation
    # model at the planner size.
    assert histories == {(world_h, world_w): 6, (planner_h, planner_w): 6}
    # The rewarder's L_align targets are at the world-model size.
    targets = np.load(paper_mini.root / "runs" / "rewarder" / "candidates" / "targets.npy")
    assert targets.shape[-2:] == (world_h, world_w)


def test_every_phase_ran_the_paper_engine_and_trained_its_parts(paper_mini):
    summaries = paper_mini.summaries
    assert list(summaries) == ["world-model", "planner", "rewarder"]  # the paper has no VAE phase
    assert all(summary["bf16"] for summary in summaries.values())
    assert summaries["world-model"]["activation_checkpointing"] is True
    assert summaries["planner"]["steps"] == 2 and summaries["rewarder"]["steps"] == 2  # 1 epoch
    for phase in summaries:
        with (paper_mini.root / "runs" / phase / "metrics.csv").open() as handle:
            rows = list(csv.DictReader(handle))
        assert rows and all(np.isfinite(float(row["loss"])) for row in rows), phase
        if phase == "world-model":  # constant after the warm-up
            assert {float(row["lr"]) for row in rows} == {1e-4}
    fresh = WorldDrive.from_preset("paper-mini", seed=0)
    world, planner, final = (
        WorldDrive.from_pretrained(paper_mini.checkpoints[phase])
        for phase in ("world-model", "planner", "rewarder")
    )
    assert world.simulation is not None and fresh.simulation is not None
    # Both TA-DiTs trained: the simulation one, then the representation one from it and fine-tuned.
    assert not _equal(_state(world.simulation), _state(fresh.simulation))
    assert not _equal(
        _state(world.simulation.world_model.transformer), _state(fresh.simulation.world_model.transformer)
    )
    assert not _equal(_state(world.world_model.transformer), _state(fresh.world_model.transformer))
    assert not _equal(_state(world.world_model), _state(world.simulation.world_model))
    assert summaries["world-model"]["representation"]["steps"] == 2
    assert summaries["world-model"]["representation"]["reached"] == 2
    assert (paper_mini.root / "runs" / "world-model" / "representation" / "metrics.csv").is_file()
    assert _equal(_state(planner.world_model), _state(world.world_model))
    assert final.simulation is not None and _equal(_state(final.simulation), _state(world.simulation))
    assert not _equal(_state(planner.planner.decoder), _state(world.planner.decoder))
    assert _equal(_state(final.planner), _state(planner.planner))
    assert not _equal(_state(final.rewarder), _state(planner.rewarder))
    # The trained model plans at the planner size and simulates at the world-model size.
    frames = torch.rand(2, 4, 3, *final.planner_image_size) * 2 - 1
    out = final.plan(frames, torch.zeros(2, 8), k=3)
    assert out.trajectories.shape == (2, 3, 8, 3) and torch.isfinite(out.rewards).all()
    assert not final.world_model.transformer.gradient_checkpointing  # switched off after training


def _world_history_latents(paper_mini) -> np.ndarray:
    world_size = get_config("paper-mini").world_model_latent_size
    for meta in (paper_mini.root / "cache").glob("*-vae*/meta.json"):
        history = np.load(meta.parent / "history.npy")
        if tuple(history.shape[-2:]) == world_size:
            return history
    raise AssertionError("no world-size latent cache")


def test_the_rewarders_targets_come_from_the_simulation_world_model(paper_mini):
    candidates = paper_mini.root / "runs" / "rewarder" / "candidates"
    stored = torch.from_numpy(np.load(candidates / "targets.npy"))
    trajectories = torch.from_numpy(np.load(candidates / "anchors.npy") + np.load(candidates / "offsets.npy"))
    history = torch.from_numpy(_world_history_latents(paper_mini))
    seeds = list(range(len(history)))  # seed 0: row i's noise is seed i (prepare_candidates)
    model = WorldDrive.from_pretrained(paper_mini.checkpoints["planner"])  # the rewarder phase's init
    targets = model.world_model_targets_from_latents(history, trajectories, seeds)
    torch.testing.assert_close(targets, stored, rtol=1e-4, atol=1e-5)
    with torch.no_grad():  # the representation TA-DiT, adapter and encoder play no part ...
        for module in (model.world_model, model.adapter, model.trajectory_encoder):
            for parameter in module.parameters():
                parameter.add_(torch.randn_like(parameter))
    torch.testing.assert_close(model.world_model_targets_from_latents(history, trajectories, seeds), targets)
    assert model.simulation is not None  # ... the simulation TA-DiT does
    with torch.no_grad():
        for parameter in model.simulation.world_model.parameters():
            parameter.add_(torch.randn_like(parameter))
    moved = model.world_model_targets_from_latents(history, trajectories, seeds)
    assert not torch.allclose(moved, targets, atol=1e-3)
