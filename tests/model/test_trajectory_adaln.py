"""The optional adaLN trajectory path of the TA-DiT (``dit_trajectory_adaln``)."""

import torch

from model.worlddrive import WorldDrive


def _inputs(model: WorldDrive) -> tuple[torch.Tensor, ...]:
    generator = torch.Generator().manual_seed(3)
    h, w = model.config.world_model_latent_size
    noisy = torch.randn(2, 5, 16, h, w, generator=generator)
    condition = torch.randn(2, 5, 16, h, w, generator=generator)
    tokens = torch.randn(2, model.config.topk, model.config.trajectory_dim, generator=generator)
    return noisy, condition, tokens, torch.tensor([999, 400])


def test_enabling_keeps_the_function_until_trained_then_tokens_modulate_it():
    model = WorldDrive.from_preset("cpu", seed=0)
    noisy, condition, tokens, t = _inputs(model)
    with torch.no_grad():
        before = model.world_model(noisy, condition, tokens, t)
        model.enable_trajectory_adaln()
        assert model.config.dit_trajectory_adaln
        torch.testing.assert_close(model.world_model(noisy, condition, tokens, t), before)
        projection = model.world_model.transformer.time_embedding.cond_proj
        projection.weight.normal_(std=0.1)
        changed = model.world_model(noisy, condition, tokens, t)
        # The pooled tokens now enter the timestep embedding: other tokens, other output.
        other = model.world_model(noisy, condition, tokens.flip(0), t)
    assert (changed - before).abs().max() > 1e-3
    assert (other - changed).abs().max() > 1e-3


def test_checkpoint_round_trip_keeps_the_path(tmp_path):
    model = WorldDrive.from_preset("cpu", seed=0)
    model.enable_trajectory_adaln()
    with torch.no_grad():
        model.world_model.transformer.time_embedding.cond_proj.weight.normal_(std=0.1)
    model.save_pretrained(tmp_path / "ckpt")
    loaded = WorldDrive.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.dit_trajectory_adaln
    noisy, condition, tokens, t = _inputs(model)
    with torch.no_grad():
        torch.testing.assert_close(
            loaded.world_model(noisy, condition, tokens, t), model.world_model(noisy, condition, tokens, t)
        )
