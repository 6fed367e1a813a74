"""What the worker runs for a batch: the WorldDrive model's ``simulate`` (TA-DiT denoising + VAE decode)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from worker.jobs import JobSpec, SimulationInput

log = logging.getLogger(__name__)

StepCallback = Callable[[int, int], None]


class BatchRunner(Protocol):
    """Turns a batch of compatible jobs into videos. ``on_step(step, total)`` is called after every
    denoising step; an exception raised inside it aborts the batch."""

    preset: str

    def __call__(
        self, specs: Sequence[JobSpec], inputs: Sequence[SimulationInput], on_step: StepCallback
    ) -> np.ndarray:
        """Returns (B, T, H, W, 3) uint8 frames, one video per job, in order."""
        ...


class ModelRunner:
    """Runs ``WorldDrive.simulate`` on one batch; rows keep their own seeds, so batching does not change
    any job's video."""

    def __init__(self, model) -> None:  # model: model.worlddrive.WorldDrive (imported lazily)
        self.model = model
        self.preset = str(model.config.preset)

    @classmethod
    def load(
        cls, checkpoint: str | Path | None, preset: str, seed: int = 0, device: str = "cpu"
    ) -> ModelRunner:
        """The checkpoint's model, or (with a warning) a seeded random-init model of ``preset``, as the
        planning service loads it."""
        from model.worlddrive import WorldDrive

        if checkpoint is not None:
            log.info("loading checkpoint %s", checkpoint)
            return cls(WorldDrive.from_pretrained(checkpoint, device=device))
        log.warning("no checkpoint given: simulating with a random-init %r model (seed %d)", preset, seed)
        return cls(WorldDrive.from_preset(preset, seed=seed, device=device))

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.model.world_model_image_size)

    def __call__(
        self, specs: Sequence[JobSpec], inputs: Sequence[SimulationInput], on_step: StepCallback
    ) -> np.ndarray:
        import torch

        steps = {spec.steps for spec in specs}
        if len(steps) != 1:
            raise ValueError(f"a batch needs one step count, got {sorted(steps)}")
        frames = torch.stack(
            [self.model.prepare_frames(list(item.frames), self.image_size) for item in inputs]
        )
        trajectories = torch.from_numpy(np.stack([item.trajectory for item in inputs]).astype(np.float32))
        video = self.model.simulate(
            frames, trajectories, steps=steps.pop(), seed=[spec.seed for spec in specs], on_step=on_step
        )
        return video.numpy()
