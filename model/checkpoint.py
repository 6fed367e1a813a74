"""Checkpoints: a directory with config.json, model.safetensors and vocabulary.json.

config.json carries the format tag, the preset and the full architecture (so a checkpoint builds
its own model); model.safetensors the weights (VAE included); vocabulary.json the anchors. Loading
checks everything and names what is wrong: a preset other than the one asked for, a tensor missing
from the file, an unexpected tensor, a shape that does not match.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from safetensors.torch import load_file, save_file

from model.presets import WorldDriveConfig
from model.vocabulary import TrajectoryVocabulary

if TYPE_CHECKING:
    from model.worlddrive import WorldDrive

FORMAT = "worlddrive-checkpoint"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
VOCABULARY_FILE = "vocabulary.json"
# Buffers added after format version 1 was fixed; older checkpoints load them at their initial values.
ADDED_LATER = ("rewarder.candidate_mean", "rewarder.candidate_std")


class CheckpointError(ValueError):
    """A checkpoint directory that cannot be loaded; the message names the file, key or tensor."""


def save_checkpoint(model: WorldDrive, path: str | Path) -> Path:
    """Write ``model`` to the directory ``path`` (created if needed)."""
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "preset": model.config.preset,
        "config": model.config.to_dict(),
        "vocabulary_file": VOCABULARY_FILE,
    }
    (root / CONFIG_FILE).write_text(json.dumps(header, indent=2))
    state = {name: tensor.detach().contiguous().cpu() for name, tensor in model.state_dict().items()}
    save_file(state, str(root / WEIGHTS_FILE), metadata={"format": FORMAT, "preset": model.config.preset})
    model.vocabulary.save(root / VOCABULARY_FILE)
    return root


def read_config(path: str | Path) -> WorldDriveConfig:
    """The architecture stored in a checkpoint directory."""
    root = Path(path)
    config_path = root / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointError(f"{config_path}: missing (not a WorldDrive checkpoint directory)")
    try:
        header = json.loads(config_path.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{config_path}: not valid JSON ({error})") from error
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{config_path}: 'format' is {header.get('format')!r}, expected {FORMAT!r}")
    if header.get("version") != FORMAT_VERSION:
        raise CheckpointError(f"{config_path}: version {header.get('version')!r} is not {FORMAT_VERSION}")
    try:
        config = WorldDriveConfig.from_dict(header["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{config_path}: bad 'config': {error}") from error
    if header.get("preset") != config.preset:
        raise CheckpointError(
            f"{config_path}: 'preset' {header.get('preset')!r} disagrees with config {config.preset!r}"
        )
    return config


def load_checkpoint(
    path: str | Path, expected_preset: str | None = None, device: str | torch.device = "cpu"
) -> WorldDrive:
    """Build the model a checkpoint describes and load its weights, strictly."""
    from model.worlddrive import WorldDrive, default_precision

    root = Path(path)
    config = read_config(root)
    if expected_preset is not None and config.preset != expected_preset:
        raise CheckpointError(f"{root}: preset is {config.preset!r}, expected {expected_preset!r}")
    vocabulary_path = root / VOCABULARY_FILE
    if not vocabulary_path.is_file():
        raise CheckpointError(f"{vocabulary_path}: missing")
    try:
        vocabulary = TrajectoryVocabulary.load(vocabulary_path)
    except (KeyError, ValueError, TypeError) as error:
        raise CheckpointError(f"{vocabulary_path}: {error}") from error
    weights_path = root / WEIGHTS_FILE
    if not weights_path.is_file():
        raise CheckpointError(f"{weights_path}: missing")
    state = load_file(str(weights_path))
    model = WorldDrive(config, vocabulary)
    expected = model.state_dict()
    for name in ADDED_LATER:  # a checkpoint written before these existed: their initial (identity) values
        if name in expected and name not in state:
            state[name] = expected[name].clone()
    missing = sorted(set(expected) - set(state))
    if missing:
        raise CheckpointError(
            f"{weights_path}: missing tensor {missing[0]!r}"
            + (f" (+{len(missing) - 1} more)" if len(missing) > 1 else "")
        )
    unexpected = sorted(set(state) - set(expected))
    if unexpected:
        raise CheckpointError(
            f"{weights_path}: unexpected tensor {unexpected[0]!r} (not part of a {config.preset!r} model)"
        )
    for name, tensor in expected.items():
        if tuple(state[name].shape) != tuple(tensor.shape):
            raise CheckpointError(
                f"{weights_path}: tensor {name!r} has shape {list(state[name].shape)}, "
                f"expected {list(tensor.shape)}"
            )
    model.load_state_dict(state, strict=True)
    model.planner.clear_query_cache()
    model.rewarder.clear_query_cache()
    model.vae.clear_padding_cache()
    model.to(device)
    vae_bf16, network_bf16 = default_precision(config.preset, torch.device(device))
    model.set_autocast(vae_bf16, network_bf16)
    return model
