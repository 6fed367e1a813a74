"""CogVideoX-2B weights (a local diffusers-layout directory) into the VAE and the TA-DiT, at ~1x memory.

The modules are built on the meta device (shapes only, no allocation, no random init), the weights
are read tensor by tensor from the directory's safetensors files (converted to fp32 one at a time)
and put in place with ``load_state_dict(..., assign=True)``, so the peak is about the fp32 model
plus one tensor, where building randomly initialised modules and copying loaded weights into them
held two or three copies. The files are read with plain reads at the offsets their safetensors
header gives, not memory-mapped: a mapping would keep every page of the (fp16) file resident in
the process until it closes, 0.4x the fp32 model on top for CogVideoX-2B.

The transformer's weights are fitted to the TA-DiT's shapes by
:func:`model.world_model.adapt_cogvideox_state_dict` (the authors' ``ta_dwm/utils/running.py``);
a checkpoint whose layer count or widths differ from the preset's is an error naming the field,
since that fitting would otherwise pad or truncate silently. Nothing is ever downloaded.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import torch
from diffusers import AutoencoderKLCogVideoX, CogVideoXTransformer3DModel
from diffusers.models.embeddings import CogVideoXPatchEmbed
from torch import nn

from model.presets import WorldDriveConfig
from model.world_model import adapt_cogvideox_state_dict, build_transformer

WEIGHTS_NAME = "diffusion_pytorch_model.safetensors"
# safetensors dtype names (https://github.com/huggingface/safetensors, format description).
DTYPES = {
    "F64": torch.float64,
    "F32": torch.float32,
    "F16": torch.float16,
    "BF16": torch.bfloat16,
    "I64": torch.int64,
    "I32": torch.int32,
    "I16": torch.int16,
    "I8": torch.int8,
    "U8": torch.uint8,
    "BOOL": torch.bool,
}


def read_safetensors(file: str | Path) -> dict[str, torch.Tensor]:
    """Every tensor of one safetensors file, floating ones as fp32, read one at a time (no mmap).

    The format: an 8-byte little-endian header length, a JSON header naming each tensor's dtype,
    shape and byte range within the data that follows."""
    weights: dict[str, torch.Tensor] = {}
    with open(file, "rb") as handle:
        (length,) = struct.unpack("<Q", handle.read(8))
        header = json.loads(handle.read(length))
        start = 8 + length
        for name, entry in header.items():
            if name == "__metadata__":
                continue
            if entry["dtype"] not in DTYPES:
                raise ValueError(f"{file}: tensor {name} has dtype {entry['dtype']}, not one torch reads")
            begin, end = entry["data_offsets"]
            raw = torch.empty(end - begin, dtype=torch.uint8)
            handle.seek(start + begin)
            if handle.readinto(raw.numpy().data) != end - begin:
                raise ValueError(f"{file}: tensor {name} is truncated")
            tensor = raw.view(DTYPES[entry["dtype"]]).reshape(entry["shape"])
            weights[name] = tensor.float() if tensor.is_floating_point() else tensor
    return weights


def _require(folder: Path, what: str) -> None:
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(
            f"no CogVideoX {what} at {folder}: expected a local CogVideoX-2B directory in diffusers "
            "layout (vae/, transformer/, scheduler/); nothing is downloaded"
        )


def read_weights(folder: str | Path) -> dict[str, torch.Tensor]:
    """Every tensor of a diffusers folder's safetensors weights (one file or an index of shards), as
    fp32 on CPU, converted one tensor at a time."""
    folder = Path(folder)
    index = folder / f"{WEIGHTS_NAME}.index.json"
    if index.is_file():
        files = sorted({folder / name for name in json.loads(index.read_text())["weight_map"].values()})
    elif (folder / WEIGHTS_NAME).is_file():
        files = [folder / WEIGHTS_NAME]
    else:
        raise FileNotFoundError(
            f"{folder}: no {WEIGHTS_NAME} (or its .index.json); only safetensors weights are read"
        )
    weights: dict[str, torch.Tensor] = {}
    for file in files:
        weights.update(read_safetensors(file))
    return weights


def _check_fits(name: str, found: object, expected: object) -> None:
    if found != expected:
        raise ValueError(f"CogVideoX {name} is {found!r}, the preset expects {expected!r}")


def _materialise_positions(module: nn.Module) -> None:
    """Recompute the non-persistent sin-cos position tables that a meta build leaves empty; any
    other tensor still on the meta device is an error naming it."""
    for child in module.modules():
        if not isinstance(child, CogVideoXPatchEmbed):
            continue
        table = getattr(child, "pos_embedding", None)
        if table is not None and table.is_meta:
            size = (child.sample_height, child.sample_width, child.sample_frames)
            child.register_buffer("pos_embedding", child._get_positional_embeddings(*size), persistent=False)
    for name, tensor in [*module.named_parameters(), *module.named_buffers()]:
        if tensor.is_meta:
            raise RuntimeError(f"{name} has no value after loading the CogVideoX weights")


def load_vae(path: str | Path, config: WorldDriveConfig) -> AutoencoderKLCogVideoX:
    """The CogVideoX VAE of ``<path>/vae``, built on meta and loaded in place."""
    folder = Path(path) / "vae"
    _require(folder, "VAE")
    vae_config = AutoencoderKLCogVideoX.load_config(str(folder), local_files_only=True)
    channels = tuple(vae_config["block_out_channels"])
    _check_fits("vae block_out_channels", channels, config.vae_block_out_channels)
    _check_fits("vae layers_per_block", vae_config["layers_per_block"], config.vae_layers_per_block)
    with torch.device("meta"):
        vae = AutoencoderKLCogVideoX.from_config(vae_config)
    vae.load_state_dict(read_weights(folder), strict=True, assign=True)
    _materialise_positions(vae)
    return vae.eval()


def load_transformer(path: str | Path, config: WorldDriveConfig) -> CogVideoXTransformer3DModel:
    """The CogVideoX transformer of ``<path>/transformer`` fitted to the TA-DiT, built on meta and
    loaded in place."""
    folder = Path(path) / "transformer"
    _require(folder, "transformer")
    source_config = CogVideoXTransformer3DModel.load_config(str(folder), local_files_only=True)
    _check_fits("transformer num_layers", source_config["num_layers"], config.dit_layers)
    _check_fits("transformer num_attention_heads", source_config["num_attention_heads"], config.dit_heads)
    _check_fits("transformer attention_head_dim", source_config["attention_head_dim"], config.dit_head_dim)
    with torch.device("meta"):
        transformer = build_transformer(config)
    target = transformer.state_dict()
    fitted = adapt_cogvideox_state_dict(read_weights(folder), target)
    for name, value in fitted.items():
        if value.is_meta:  # a tensor CogVideoX lacks and the fitting zero-fills
            fitted[name] = torch.zeros(value.shape, dtype=value.dtype)
    transformer.load_state_dict(fitted, strict=True, assign=True)
    _materialise_positions(transformer)
    return transformer.eval()


__all__ = ["load_transformer", "load_vae", "read_safetensors", "read_weights"]
