"""CogVideoX weights built on meta and loaded in place (model.cogvideox): the same tensors as the
plain loaders, fp16 files read as fp32, and a directory that does not fit the preset refused."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from diffusers import AutoencoderKLCogVideoX, CogVideoXDDIMScheduler, CogVideoXTransformer3DModel

from model import cogvideox
from model.presets import COGVIDEOX_SCHEDULER, paper_mini_config
from model.vae import load_pretrained_vae
from model.world_model import load_pretrained_transformer
from model.worlddrive import WorldDrive


@pytest.fixture(scope="module")
def cogvideox_dir(tmp_path_factory):
    """A CogVideoX-style directory with paper-mini's shapes (16 in-channels, 4096-d text), in fp16."""
    root = tmp_path_factory.mktemp("cogvideox-mini")
    config = paper_mini_config()
    torch.manual_seed(0)
    CogVideoXTransformer3DModel(
        num_attention_heads=config.dit_heads,
        attention_head_dim=config.dit_head_dim,
        in_channels=16,
        out_channels=16,
        time_embed_dim=config.dit_time_embed_dim,
        text_embed_dim=4096,
        num_layers=config.dit_layers,
        sample_width=8,
        sample_height=4,
        sample_frames=17,
        max_text_seq_length=config.topk,
    ).half().save_pretrained(root / "transformer")
    AutoencoderKLCogVideoX(
        block_out_channels=config.vae_block_out_channels,
        norm_num_groups=config.vae_norm_num_groups,
        layers_per_block=config.vae_layers_per_block,
        latent_channels=16,
    ).half().save_pretrained(root / "vae")
    CogVideoXDDIMScheduler(**COGVIDEOX_SCHEDULER).save_pretrained(root / "scheduler")
    return root


def test_meta_loading_gives_the_plain_loaders_tensors_in_fp32(cogvideox_dir):
    config = paper_mini_config()
    plain = load_pretrained_transformer(cogvideox_dir, config).state_dict()
    transformer = cogvideox.load_transformer(cogvideox_dir, config)
    loaded = transformer.state_dict()
    assert loaded.keys() == plain.keys()
    for name, value in loaded.items():
        assert value.dtype == torch.float32 and not value.is_meta, name
        torch.testing.assert_close(value, plain[name].float(), rtol=0, atol=0, msg=name)
    reference = load_pretrained_transformer(cogvideox_dir, config).patch_embed.pos_embedding
    torch.testing.assert_close(transformer.patch_embed.pos_embedding, reference)  # recomputed
    vae = cogvideox.load_vae(cogvideox_dir, config).state_dict()
    for name, value in load_pretrained_vae(cogvideox_dir).state_dict().items():
        torch.testing.assert_close(vae[name], value.float(), rtol=0, atol=0, msg=name)


def test_the_safetensors_reader_reads_what_safetensors_writes(tmp_path):
    from safetensors.torch import load_file, save_file

    tensors = {
        "half": torch.randn(3, 5).half(),
        "brain": torch.randn(2, 2, 2).bfloat16(),
        "index": torch.arange(7),
        "flag": torch.tensor([True, False]),
        "scalar": torch.tensor(2.5),
    }
    save_file(tensors, tmp_path / "x.safetensors", metadata={"format": "pt"})
    read = cogvideox.read_safetensors(tmp_path / "x.safetensors")
    for name, value in load_file(tmp_path / "x.safetensors").items():
        expected = value.float() if value.is_floating_point() else value
        assert read[name].dtype == expected.dtype and torch.equal(read[name], expected), name


def test_from_preset_loads_the_directory_and_plans(cogvideox_dir):
    model = WorldDrive.from_preset("paper-mini", cogvideox_path=cogvideox_dir)
    weight = model.world_model.transformer.transformer_blocks[0].attn1.to_q.weight
    assert weight.dtype == torch.float32 and weight.device.type == "cpu"
    torch.testing.assert_close(model.planner.wm_proj.weight, model.world_model.patch_proj.weight)
    frames = torch.rand(1, 4, 3, *model.planner_image_size) * 2 - 1
    assert torch.isfinite(model.plan(frames, torch.zeros(1, 8), k=2).rewards).all()


def test_a_directory_of_other_shapes_is_refused_by_name(cogvideox_dir):
    deeper = dataclasses.replace(paper_mini_config(), dit_layers=3)
    with pytest.raises(ValueError, match="num_layers"):
        cogvideox.load_transformer(cogvideox_dir, deeper)
    wider = dataclasses.replace(paper_mini_config(), vae_block_out_channels=(8, 8, 8, 8))
    with pytest.raises(ValueError, match="block_out_channels"):
        cogvideox.load_vae(cogvideox_dir, wider)
    with pytest.raises(ValueError, match="paper"):
        WorldDrive.from_preset("cpu", cogvideox_path=cogvideox_dir)
