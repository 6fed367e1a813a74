import pytest
import torch

from model.presets import WorldDriveConfig, cpu_config, get_config, paper_config
from model.worlddrive import WorldDrive


def test_paper_preset_shapes_on_meta_device():
    model = WorldDrive.from_preset("paper", device="meta")
    config = model.config
    dit_parameters = sum(p.numel() for p in model.world_model.parameters())
    assert 1.68e9 < dit_parameters < 1.70e9  # CogVideoX-2B DiT, ~1.69 B
    assert config.planner_image_size == (512, 1024) and config.world_model_image_size == (256, 512)
    assert config.num_visual_tokens == 2048 and config.num_future_queries == 2048
    assert config.dit_width == 1920 and config.dit_layers == 30
    assert len(model.planner.decoder.layers) == 8 and config.planner_dim == 512
    assert config.topk == 5 and config.num_anchors == 256
    assert model.planner.wm_proj.weight.shape == (1920, 32, 2, 2)
    assert model.world_model.transformer.patch_embed.text_proj.weight.shape == (1920, 512)
    assert model.rewarder.future_queries.weight.shape == (2048, 512)
    vae_parameters = sum(p.numel() for p in model.vae.parameters())
    assert 2.1e8 < vae_parameters < 2.2e8  # CogVideoX-2B VAE, ~215.6 M


def test_paper_preset_without_weights_directory_fails_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        WorldDrive.from_preset("paper", cogvideox_path=tmp_path / "absent")


def test_config_round_trip_and_unknown_keys():
    for config in (cpu_config(), paper_config()):
        assert WorldDriveConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown WorldDrive config keys"):
        WorldDriveConfig.from_dict({**cpu_config().to_dict(), "dit_layerz": 3})
    with pytest.raises(ValueError, match="unknown preset"):
        get_config("gpu")


def test_cpu_preset_latent_geometry(cpu_model):
    height, width = cpu_model.planner_image_size
    frames = torch.zeros(1, 4, 3, height, width)
    latents = cpu_model.vae.encode_history(frames)
    assert latents.shape == (1, 2, 16, height // 8, width // 8)
