"""Loading CogVideoX weights from a local diffusers-layout directory (a small one written here)."""

import dataclasses

import pytest
import torch
from diffusers import AutoencoderKLCogVideoX, CogVideoXDDIMScheduler, CogVideoXTransformer3DModel

from model.presets import COGVIDEOX_SCHEDULER, cpu_config
from model.vae import load_pretrained_vae
from model.world_model import (
    adapt_cogvideox_state_dict,
    build_transformer,
    load_pretrained_scheduler_config,
    load_pretrained_transformer,
)


@pytest.fixture(scope="module")
def cogvideox_dir(tmp_path_factory):
    """A CogVideoX-style directory: T2V transformer (16 in-channels, 4096-d text), VAE, scheduler."""
    root = tmp_path_factory.mktemp("cogvideox")
    config = cpu_config()
    torch.manual_seed(0)
    transformer = CogVideoXTransformer3DModel(
        num_attention_heads=config.dit_heads,
        attention_head_dim=config.dit_head_dim,
        in_channels=16,
        out_channels=16,
        time_embed_dim=config.dit_time_embed_dim,
        text_embed_dim=4096,
        num_layers=config.dit_layers,
        sample_width=16,
        sample_height=8,
        sample_frames=17,
        max_text_seq_length=config.topk,
    )
    transformer.save_pretrained(root / "transformer")
    AutoencoderKLCogVideoX(
        block_out_channels=(8, 8, 8, 8), norm_num_groups=4, layers_per_block=1, latent_channels=16
    ).save_pretrained(root / "vae")
    CogVideoXDDIMScheduler(**COGVIDEOX_SCHEDULER).save_pretrained(root / "scheduler")
    return root, transformer


def test_transformer_weights_are_fitted_by_padding_and_truncation(cogvideox_dir):
    root, source = cogvideox_dir
    transformer = load_pretrained_transformer(root, cpu_config())
    patch = transformer.patch_embed.proj.weight  # (width, 32, 2, 2)
    torch.testing.assert_close(patch[:, :16], source.patch_embed.proj.weight)
    assert torch.all(patch[:, 16:] == 0)
    text = transformer.patch_embed.text_proj.weight  # (width, 128) from (width, 4096)
    torch.testing.assert_close(text, source.patch_embed.text_proj.weight[:, : text.shape[1]])
    torch.testing.assert_close(
        transformer.transformer_blocks[0].attn1.to_q.weight, source.transformer_blocks[0].attn1.to_q.weight
    )


def test_vae_and_scheduler_load_from_local_directory(cogvideox_dir):
    root, _ = cogvideox_dir
    vae = load_pretrained_vae(root)
    assert vae.config.latent_channels == 16
    scheduler = load_pretrained_scheduler_config(root)
    assert scheduler["prediction_type"] == "v_prediction" and scheduler["timestep_spacing"] == "trailing"
    assert scheduler["rescale_betas_zero_snr"] is True


def test_missing_directories_and_tensors_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="transformer"):
        load_pretrained_transformer(tmp_path, cpu_config())
    with pytest.raises(FileNotFoundError, match="vae"):
        load_pretrained_vae(tmp_path)
    target = build_transformer(cpu_config()).state_dict()
    source = dict(target)
    del source["norm_final.weight"]
    with pytest.raises(KeyError, match="norm_final.weight"):
        adapt_cogvideox_state_dict(source, target)


def test_trajectory_adaln_starts_at_zero_when_cogvideox_lacks_it(cogvideox_dir):
    root, source = cogvideox_dir
    config = dataclasses.replace(cpu_config(), dit_trajectory_adaln=True)
    transformer = load_pretrained_transformer(root, config)
    assert torch.all(transformer.time_embedding.cond_proj.weight == 0)
    torch.testing.assert_close(
        transformer.time_embedding.linear_1.weight, source.time_embedding.linear_1.weight
    )
