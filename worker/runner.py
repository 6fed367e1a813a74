"""What the worker runs for a batch: the WorldDrive model's ``simulate`` (TA-DiT denoising + VAE decode).

:class:`ModelRunner` implements :class:`worker.loop.BatchRunner`. The loop does not import this
module, so the job loop (and ``worlddrive --help``, which lists the benchmarks built on it) loads no
torch.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from model.worlddrive import WorldDrive
from worker.jobs import JobSpec, SimulationInput
from worker.loop import StepCallback
from worlddrive.loading import load_model

if TYPE_CHECKING:
    from model.export.decode import DecoderChoice

log = logging.getLogger(__name__)

# The exported runtimes the VAE decode can run on (model.export.decode), tried in this order.
DECODE_RUNTIMES = ("openvino", "onnxruntime")


class ModelRunner:
    """Runs ``WorldDrive.simulate`` on one batch; rows keep their own seeds, so batching does not change
    any job's video."""

    def __init__(self, model: WorldDrive) -> None:
        self.model = model
        self.preset = str(model.config.preset)
        self.decode_choice: DecoderChoice | None = None  # see choose_decode_runtime

    @classmethod
    def load(
        cls, checkpoint: str | Path | None, preset: str, seed: int = 0, device: str | torch.device = "cpu"
    ) -> ModelRunner:
        """A runner around :func:`worlddrive.loading.load_model`, the loader the service uses too."""
        return cls(load_model(checkpoint, preset, seed, device))

    def choose_decode_runtime(self, setting: str, export_root: Path | None) -> DecoderChoice | None:
        """Decode videos on the runtime ``setting`` names (``WORLDDRIVE_SIMULATION_DECODE_RUNTIME``).

        ``auto``: every exported decoder is checked against PyTorch and timed beside it at batch 1
        (:func:`model.export.decode.choose_decoder`); the fastest that passes decodes, so PyTorch stays
        where it is faster. A runtime named: it decodes if it passes the check, faster or not;
        PyTorch otherwise. ``torch``: nothing is exported or checked (returns None). Logged.
        """
        from model.export import decode

        self.model.decode_runtime = None
        if setting == "torch":
            log.info("VAE decode on torch (WORLDDRIVE_SIMULATION_DECODE_RUNTIME=torch)")
            return None
        if setting not in ("auto", *DECODE_RUNTIMES):
            expected = ", ".join(("auto", "torch", *DECODE_RUNTIMES))
            raise ValueError(f"unknown decode runtime {setting!r}; expected one of {expected}")
        if export_root is None:
            raise ValueError(f"the decode runtime {setting!r} needs an export directory")
        candidates = DECODE_RUNTIMES if setting == "auto" else (setting,)
        choice = decode.choose_decoder(self.model, candidates, root=export_root, batch=1)
        if setting != "auto" and choice.name != setting:
            report = choice.candidates[setting]
            if report["status"] == "ok":  # it passed but torch was faster: named, so it decodes anyway
                report["status"], choice.candidates["torch"]["status"] = "chosen", "ok"
                choice = decode.DecoderChoice(
                    setting, decode.build_decoder(self.model, setting, export_root), choice.candidates
                )
            else:
                log.warning(
                    "WORLDDRIVE_SIMULATION_DECODE_RUNTIME=%s is not used (%s: %s); decoding on torch",
                    setting,
                    report["status"],
                    report.get("reason", ""),
                )
        for name, outcome in choice.candidates.items():
            if outcome["status"] not in ("chosen", "ok"):
                log.info("VAE decode on %s skipped: %s (%s)", name, outcome["status"], outcome.get("reason"))
        self.model.decode_runtime = choice.decode
        self.decode_choice = choice
        log.info(
            "%s (WORLDDRIVE_SIMULATION_DECODE_RUNTIME=%s, exports in %s)",
            choice.summary(),
            setting,
            export_root,
        )
        return choice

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
