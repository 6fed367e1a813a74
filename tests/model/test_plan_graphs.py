"""TorchScript plan graphs: the same values as eager, dropped when weights or precision change."""

from __future__ import annotations

import pytest
import torch

from model.types import EGO_STATUS_DIM, NUM_HISTORY_FRAMES
from model.worlddrive import WorldDrive


@pytest.fixture(scope="module")
def model() -> WorldDrive:
    return WorldDrive.from_preset("cpu", seed=3)


def inputs(model: WorldDrive, batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    height, width = model.planner_image_size
    frames = torch.rand(batch, NUM_HISTORY_FRAMES, 3, height, width, generator=generator) * 2 - 1
    ego = torch.randn(batch, EGO_STATUS_DIM, generator=generator)
    return frames, ego


def plan_without_graphs(model: WorldDrive, frames: torch.Tensor, ego: torch.Tensor, k: int):
    graphs, model.plan_graphs = model.plan_graphs, None
    try:
        return model.plan(frames, ego, k)
    finally:
        model.plan_graphs = graphs


@pytest.mark.parametrize("bf16", [False, True])
def test_traced_plan_equals_eager_bit_for_bit(model, bf16):
    model.set_autocast(bf16)
    model.trace_plan([1, 2])
    assert model.plan_graphs is not None and model.plan_graphs.batch_sizes == [1, 2]
    for batch, seed in ((1, 0), (2, 1), (1, 2)):  # new inputs, not the zeros it was traced on
        frames, ego = inputs(model, batch, seed)
        traced = model.plan(frames, ego, k=4)
        eager = plan_without_graphs(model, frames, ego, k=4)
        for name in ("trajectories", "planner_scores", "rewards", "selected"):
            assert torch.equal(getattr(traced, name), getattr(eager, name)), name
        for key, values in traced.sub_scores.items():
            assert torch.equal(values, eager.sub_scores[key]), key


def test_untraced_batch_sizes_run_eagerly(model):
    model.set_autocast(False)
    model.trace_plan([1])
    frames, ego = inputs(model, 3, 5)
    assert torch.equal(model.plan(frames, ego).rewards, plan_without_graphs(model, frames, ego, 5).rewards)


def test_precision_change_and_training_drop_the_graphs(model):
    model.set_autocast(False)
    model.trace_plan([1])
    model.set_autocast(True)
    assert model.plan_graphs is None
    model.trace_plan([1])
    model.eval()  # eval keeps them: weights do not change
    assert model.plan_graphs is not None
    model.train()
    assert model.plan_graphs is None
    model.eval()
    with pytest.raises(ValueError, match="eval mode"):
        model.train()
        model.trace_plan([1])
    model.eval()
