"""The one model loader of both deployables: a checkpoint directory, or a random-init preset.

``worlddrive serve`` and ``worlddrive worker`` load the model the same way, so a worker beside the
service simulates with the weights the service plans with. Without a checkpoint the model is a seeded
random initialisation of ``preset``: the service still runs end to end (tests, a first ``make run``),
and the warning says that its plans and videos are meaningless.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch

from model.worlddrive import WorldDrive
from worlddrive.settings import Settings

log = logging.getLogger(__name__)


class DeviceUnavailable(RuntimeError):
    """``WORLDDRIVE_DEVICE`` names a device this process cannot use (a start-up error)."""


def resolve_device(setting: str) -> torch.device:
    """The torch device of a ``WORLDDRIVE_DEVICE`` value (validated by :class:`Settings`), checked
    against what torch sees here: CUDA asked for where there is none, or a GPU index past the
    last, raises :class:`DeviceUnavailable` naming the setting; never a silent CPU fall-back."""
    device = torch.device(setting)
    if device.type != "cuda":
        return device
    if not torch.cuda.is_available():
        raise DeviceUnavailable(
            f"WORLDDRIVE_DEVICE={setting} (or --device {setting}): CUDA is not available to this process "
            f"(torch {torch.__version__}: torch.cuda.is_available() is false). Use WORLDDRIVE_DEVICE=cpu, "
            "or run a CUDA build of torch on a machine with a GPU (the Dockerfile.cuda image)"
        )
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise DeviceUnavailable(
            f"WORLDDRIVE_DEVICE={setting}: torch sees {count} CUDA device(s), cuda:0 .. cuda:{count - 1}"
        )
    return device if device.index is not None else torch.device("cuda", torch.cuda.current_device())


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


def resolve_export_root(settings: Settings, model: WorldDrive, checkpoint: str | Path | None) -> Path:
    """Where the exported graphs of ``model`` live (the plan runtimes' and the worker's VAE decode):
    ``WORLDDRIVE_EXPORT_DIR`` when set, else ``<checkpoint>/export`` when the checkpoint directory is
    writable, else ``<data_dir>/export/<preset>-<weights digest>``. Each export there is checked
    against its manifest before it is used, and rebuilt when stale or corrupt."""
    if settings.export_dir is not None:
        return Path(settings.export_dir)
    from model.export import manifest

    # manifest.default_export_root's rule, checked here first: beside a writable checkpoint the
    # weights digest (seconds for a large model) is not needed.
    if checkpoint is not None and Path(checkpoint).is_dir() and os.access(checkpoint, os.W_OK):
        return Path(checkpoint) / "export"
    weights = manifest.weights_digest(model)
    return manifest.default_export_root(model, None, weights, cache_root=Path(settings.data_dir) / "export")
