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
    # Futures are encoded at the world-model size only; the planner's cache holds histories.
    assert histories == {(world_h, world_w): 6, (planner_h, planner_w): 0}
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
    assert not _equal(_state(world.world_model), _state(fresh.world_model))
    assert not _equal(_state(world.world_model.transformer), _state(fresh.world_model.transformer))
    assert _equal(_state(planner.world_model), _state(world.world_model))
    assert not _equal(_state(planner.planner.decoder), _state(world.planner.decoder))
    assert _equal(_state(final.planner), _state(planner.planner))
    assert not _equal(_state(final.rewarder), _state(planner.rewarder))
    # The trained model plans at the planner size and simulates at the world-model size.
    frames = torch.rand(2, 4, 3, *final.planner_image_size) * 2 - 1
    out = final.plan(frames, torch.zeros(2, 8), k=3)
    assert out.trajectories.shape == (2, 3, 8, 3) and torch.isfinite(out.rewards).all()
    assert not final.world_model.transformer.gradient_checkpointing  # switched off after training
