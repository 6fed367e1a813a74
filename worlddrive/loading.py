"""The one model loader of both deployables: a checkpoint directory, or a random-init preset.

``worlddrive serve`` and ``worlddrive worker`` load the model the same way, so a worker beside the
service simulates with the weights the service plans with. Without a checkpoint the model is a seeded
random initialisation of ``preset``: the service still runs end to end (tests, a first ``make run``),
and the warning says that its plans and videos are meaningless.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from model.worlddrive import WorldDrive

log = logging.getLogger(__name__)


def load_model(
    checkpoint: str | Path | None, preset: str, seed: int = 0, device: str | torch.device = "cpu"
) -> WorldDrive:
    """The checkpoint's model, or (``checkpoint`` None, with a warning) a random-init ``preset`` model.

    Callers pass :meth:`worlddrive.settings.Settings.resolved_checkpoint`, which falls back to the
    shipped checkpoint when ``WORLDDRIVE_CHECKPOINT`` is unset.
    """
    if checkpoint is not None:
        log.info("loading checkpoint %s", checkpoint)
        return WorldDrive.from_pretrained(checkpoint, device=device)
    log.warning(
        "no checkpoint (WORLDDRIVE_CHECKPOINT unset and checkpoints/worlddrive-cpu absent): using a "
        "RANDOM-INIT %r model (seed %d); its plans and videos are meaningless",
        preset,
        seed,
    )
    return WorldDrive.from_preset(preset, seed=seed, device=device)
