"""Each loss decreases when overfitting one small batch (a few optimiser steps on the cpu preset)."""

import torch

from model.planner import planner_loss
from model.rewarder import alignment_loss, reward_loss
from model.world_model import world_model_loss
from model.worlddrive import WorldDrive


def _fit(parameters, loss_fn, steps: int, lr: float) -> tuple[float, float]:
    optimiser = torch.optim.Adam(parameters, lr=lr)
    first = None
    for _ in range(steps):
        optimiser.zero_grad()
        loss = loss_fn()
        loss.backward()
        optimiser.step()
        first = float(loss.detach()) if first is None else first
    with torch.no_grad():
        last = float(loss_fn())
    return first, last


def _model() -> WorldDrive:
    model = WorldDrive.from_preset("cpu", seed=0)
    model.set_autocast(False)
    return model


def _batch(model: WorldDrive, size: tuple[int, int], batch: int = 2):
    generator = torch.Generator().manual_seed(0)
    return torch.rand(batch, 4, 3, *size, generator=generator) * 2 - 1


def test_world_model_loss_decreases():
    model = _model()
    frames = _batch(model, model.world_model_image_size)
    with torch.no_grad():
        history = model.vae.encode_history(frames)
        future = model.vae.encode_video(torch.rand(2, 9, 3, *model.world_model_image_size) * 2 - 1)
    trajectories = torch.from_numpy(model.vocabulary.anchors[[10, 100]].copy())
    model.train()
    parameters = [
        *model.world_model.parameters(),
        *model.adapter.parameters(),
        *model.trajectory_encoder.parameters(),
    ]

    def loss_fn():
        generator = torch.Generator().manual_seed(0)  # same t and noise every step: overfit one draw
        tokens = model.trajectory_tokens(trajectories)
        return world_model_loss(model.world_model, history, future, model.adapter(history), tokens, generator)

    first, last = _fit(parameters, loss_fn, steps=8, lr=2e-3)
    assert last < 0.7 * first


def test_planner_loss_decreases_with_frozen_inherited_parts():
    model = _model()
    frames = _batch(model, model.planner_image_size)
    ego = torch.randn(2, 8, generator=torch.Generator().manual_seed(1))
    expert = torch.from_numpy(model.vocabulary.anchors[[30, 150]].copy()) + 0.3
    sim_targets = torch.rand(2, model.config.num_anchors, 5, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        adapted = model.adapter(model.vae.encode_history(frames))
    for module in model.planner.frozen_modules():
        module.requires_grad_(False)
    model.planner.train()
    frozen_before = model.planner.wm_proj.weight.clone()
    trainable = [p for p in model.planner.parameters() if p.requires_grad]

    def loss_fn():
        return planner_loss(model.planner(adapted, ego), model.anchors, expert, sim_targets)[0]

    first, last = _fit(trainable, loss_fn, steps=8, lr=2e-3)
    assert last < 0.8 * first
    assert torch.equal(model.planner.wm_proj.weight, frozen_before)


def test_rewarder_losses_decrease():
    model = _model()
    frames = _batch(model, model.planner_image_size)
    ego = torch.randn(2, 8, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        adapted = model.adapter(model.vae.encode_history(frames))
        planner_out = model.planner(adapted, ego)
        # Each row ranks different anchors; a candidate's PDMS belongs to the candidate.
        candidates = model.anchors[torch.tensor([[1, 50, 90, 130, 170, 210], [210, 1, 170, 50, 90, 130]])]
        offsets = torch.zeros_like(candidates)
        tokens = model.planner.trajectory_encoder.encode_candidates(candidates, offsets)
        targets = model.world_model_targets(_batch(model, model.world_model_image_size), candidates, seed=0)
    pdms = torch.tensor([[0.2, 0.5, 0.7, 0.9, 0.95, 0.99], [0.99, 0.2, 0.95, 0.5, 0.7, 0.9]])
    model.rewarder.train()

    def loss_fn():
        out = model.rewarder(planner_out.visual_tokens, tokens)
        return reward_loss(out.rewards, pdms) + alignment_loss(out.future_latents, targets)

    first, last = _fit(model.rewarder.parameters(), loss_fn, steps=10, lr=2e-3)
    assert last < 0.7 * first
    model.rewarder.eval()
    with torch.no_grad():
        rewards = model.rewarder(planner_out.visual_tokens, tokens).rewards
    # After fitting, the rewarder ranks each row's best-PDMS candidate first.
    assert torch.equal(rewards.argmax(dim=1), pdms.argmax(dim=1))


def test_reward_loss_pairs_and_weights():
    pdms = torch.tensor([[0.9, 0.5, 0.9002]])
    rewards = torch.tensor([[1.0, 0.0, 0.0]])
    # Valid pairs: (0 > 1) and (2 > 1); (2, 0) is within the margin. Loser 1 has PDMS 0.5 -> weight 5.
    expected = (
        5
        * (
            -torch.nn.functional.logsigmoid(torch.tensor(1.0))
            - torch.nn.functional.logsigmoid(torch.tensor(0.0))
        )
        / 2
    )
    torch.testing.assert_close(reward_loss(rewards, pdms), expected)


def test_vae_trains_from_scratch_on_cpu_preset():
    model = _model()
    vae = model.vae
    vae.requires_grad_(True)
    vae.train()
    clip = torch.rand(1, 9, 3, 16, 32, generator=torch.Generator().manual_seed(0)) * 2 - 1

    def loss_fn():
        latents = vae.encode_video(clip)
        return torch.nn.functional.mse_loss(vae.decode(latents), clip)

    first, last = _fit(vae.parameters(), loss_fn, steps=4, lr=3e-3)
    assert last < first
