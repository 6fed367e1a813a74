"""Helpers the phases share: building/loading the model, freezing, saving."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch import nn

from model.vocabulary import TrajectoryVocabulary
from model.worlddrive import WorldDrive

BENCHMARK_VOCABULARY_SOURCE = "procedural-train-kmeans"


def freeze(module: nn.Module) -> nn.Module:
    """No gradients and eval mode (BatchNorm statistics and dropout fixed)."""
    module.requires_grad_(False)
    module.eval()
    return module


def load_model(
    init: str | Path | None,
    preset: str,
    seed: int,
    anchors: np.ndarray | None = None,
    cogvideox_path: str | Path | None = None,
) -> WorldDrive:
    """The phase's starting model: a checkpoint directory, or a fresh preset (seeded; its VAE and
    DiT from a local CogVideoX-2B directory when ``cogvideox_path`` is given).

    A fresh model gets ``anchors`` as its vocabulary when given (the benchmark's k-means anchors).
    The model's own autocast is switched off (it is a serving knob; the trainer autocasts).
    """
    if init is not None:
        if cogvideox_path is not None:
            raise ValueError("cogvideox_path initialises a fresh model: give it or init, not both")
        model = WorldDrive.from_pretrained(init, preset=preset)
    else:
        model = WorldDrive.from_preset(preset, seed=seed, cogvideox_path=cogvideox_path)
        if anchors is not None:
            model.set_vocabulary(TrajectoryVocabulary(anchors, source=BENCHMARK_VOCABULARY_SOURCE))
    model.set_autocast(vae=False, networks=False)
    return model


def check_vocabulary(model: WorldDrive, anchors: np.ndarray) -> None:
    """Refuse a cache whose per-anchor targets were computed for another vocabulary."""
    if model.vocabulary.anchors.shape != anchors.shape or not np.allclose(
        model.vocabulary.anchors, anchors, atol=1e-4
    ):
        raise ValueError(
            "the model's vocabulary differs from the cache's anchors: the PDM targets would not match"
        )


def save_model(model: WorldDrive, out: str | Path) -> Path:
    """Write a WorldDrive checkpoint directory (``save_pretrained``)."""
    model.eval()
    model.save_pretrained(out)
    return Path(out)
