"""Checkpoint files: a directory with config.json, model.safetensors and vocabulary.json.

config.json carries the format tag, the preset, the full architecture (so a checkpoint builds its own
model) and a ``release`` record (the checkpoint's name and version and the source commit that wrote
it); model.safetensors the weights (VAE included); vocabulary.json the anchors. This module only
reads and writes those files and checks what it reads, naming what is wrong: a preset other than the
one asked for, a tensor missing from the file, an unexpected tensor, a shape that does not match.
Building the model from them is :meth:`model.worlddrive.WorldDrive.from_pretrained`.
"""

from __future__ import annotations

import datetime as dt
import json
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from model.presets import WorldDriveConfig
from model.vocabulary import TrajectoryVocabulary

FORMAT = "worlddrive-checkpoint"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
VOCABULARY_FILE = "vocabulary.json"
# Buffers added after format version 1 was fixed; older checkpoints load them at their initial values.
ADDED_LATER = {"rewarder.candidate_mean": 0.0, "rewarder.candidate_std": 1.0}  # name -> initial value


class CheckpointError(ValueError):
    """A checkpoint directory that cannot be loaded; the message names the file, key or tensor."""


@dataclass(frozen=True)
class CheckpointFiles:
    """What a checkpoint directory holds, read and checked (the weights not yet matched to a model)."""

    root: Path
    config: WorldDriveConfig
    vocabulary: TrajectoryVocabulary
    state: dict[str, torch.Tensor]
    release: dict[str, Any]


def source_commit() -> str | None:
    """The git commit of the source tree this module runs from, or None outside a git checkout."""
    try:
        result = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = result.stdout.strip()
    return commit if result.returncode == 0 and commit else None


def write_checkpoint(
    path: str | Path,
    config: WorldDriveConfig,
    state: Mapping[str, torch.Tensor],
    vocabulary: TrajectoryVocabulary,
    *,
    name: str | None = None,
    version: str | None = None,
) -> Path:
    """Write the three files into the directory ``path`` (created if needed).

    ``release`` records ``name`` (default: the directory's name), ``version``, the source commit and
    the date, so a checkpoint says what it is without a work log beside it."""
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "preset": config.preset,
        "release": {
            "name": name or root.resolve().name,
            "version": version,
            "commit": source_commit(),
            "saved": dt.date.today().isoformat(),
        },
        "config": config.to_dict(),
        "vocabulary_file": VOCABULARY_FILE,
    }
    (root / CONFIG_FILE).write_text(json.dumps(header, indent=2))
    tensors = {name: tensor.detach().contiguous().cpu() for name, tensor in state.items()}
    save_file(tensors, str(root / WEIGHTS_FILE), metadata={"format": FORMAT, "preset": config.preset})
    vocabulary.save(root / VOCABULARY_FILE)
    return root


def _read_header(root: Path) -> dict[str, Any]:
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
    return header


def read_config(path: str | Path) -> WorldDriveConfig:
    """The architecture stored in a checkpoint directory."""
    root = Path(path)
    header = _read_header(root)
    try:
        config = WorldDriveConfig.from_dict(header["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{root / CONFIG_FILE}: bad 'config': {error}") from error
    if header.get("preset") != config.preset:
        raise CheckpointError(
            f"{root / CONFIG_FILE}: 'preset' {header.get('preset')!r} disagrees with config {config.preset!r}"
        )
    return config


def read_release(path: str | Path) -> dict[str, Any]:
    """The ``release`` record of a checkpoint (empty for one written before releases were recorded)."""
    release = _read_header(Path(path)).get("release") or {}
    return dict(release) if isinstance(release, dict) else {}


def read_checkpoint(path: str | Path, expected_preset: str | None = None) -> CheckpointFiles:
    """Read and check config, vocabulary and weights of a checkpoint directory."""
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
    return CheckpointFiles(root, config, vocabulary, load_file(str(weights_path)), read_release(root))


def matched_state(files: CheckpointFiles, expected: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The checkpoint's tensors for a model whose ``state_dict()`` is ``expected``, strictly: every
    missing, unexpected or mis-shaped tensor is an error naming it (``ADDED_LATER`` buffers a
    checkpoint predates take the model's initial values)."""
    weights_path = files.root / WEIGHTS_FILE
    state = dict(files.state)
    for name, value in ADDED_LATER.items():
        if name in expected and name not in state:
            state[name] = torch.full(tuple(expected[name].shape), value)
    missing = sorted(set(expected) - set(state))
    if missing:
        raise CheckpointError(
            f"{weights_path}: missing tensor {missing[0]!r}"
            + (f" (+{len(missing) - 1} more)" if len(missing) > 1 else "")
        )
    unexpected = sorted(set(state) - set(expected))
    if unexpected:
        raise CheckpointError(
            f"{weights_path}: unexpected tensor {unexpected[0]!r} "
            f"(not part of a {files.config.preset!r} model)"
        )
    for name, tensor in expected.items():
        if tuple(state[name].shape) != tuple(tensor.shape):
            raise CheckpointError(
                f"{weights_path}: tensor {name!r} has shape {list(state[name].shape)}, "
                f"expected {list(tensor.shape)}"
            )
    return state
