"""What the worker runs for a batch: the WorldDrive model's ``simulate`` (TA-DiT denoising + VAE decode).

:class:`ModelRunner` implements :class:`worker.loop.BatchRunner`. The loop does not import this
module, so the job loop (and ``worlddrive --help``, which lists the benchmarks built on it) loads no
torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from model.worlddrive import WorldDrive
from worker.jobs import JobSpec, SimulationInput
from worker.loop import StepCallback
from worlddrive.loading import load_model


class ModelRunner:
    """Runs ``WorldDrive.simulate`` on one batch; rows keep their own seeds, so batching does not change
    any job's video."""

    def __init__(self, model: WorldDrive) -> None:
        self.model = model
        self.preset = str(model.config.preset)

    @classmethod
    def load(
        cls, checkpoint: str | Path | None, preset: str, seed: int = 0, device: str = "cpu"
    ) -> ModelRunner:
        """A runner around :func:`worlddrive.loading.load_model`, the loader the service uses too."""
        return cls(load_model(checkpoint, preset, seed, device))

    @property
    def image_size(self) -> tuple[int, int]:
        height, width = self.model.world_model_image_size
        return int(height), int(width)

    def __call__(
        self, specs: Sequence[JobSpec], inputs: Sequence[SimulationInput], on_step: StepCallback
    ) -> np.ndarray:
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
