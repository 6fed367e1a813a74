"""The ``/plan`` steps around the model, without FastAPI, named after LitServe's ``LitAPI`` hooks.

A request goes through them in this order (:class:`service.plan.service.PlanService` drives them,
the route ``service.routes.plan`` only speaks HTTP):

1. :meth:`PlanAPI.decode_request`, in a worker thread: the frames' bytes are decoded, resized and
   normalised into the model's input. Every bad frame is a 422 naming it here, before the request
   is queued, so no bad input reaches (and fails) a batch.
2. The micro-batcher groups queued requests and runs :meth:`PlanAPI.run_batch` on an inference
   thread: :meth:`batch` (stack the rows) -> :meth:`predict` (one ``WorldDrive.plan`` call, each row
   with its own k) -> :meth:`unbatch` (one result per request, in order, with the model's own
   selection).
3. :meth:`PlanAPI.encode_response`: a result as the :class:`PlanResponse` of the JSON answer, or
   :meth:`render_png` for ``?render=png``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.types import DRIVING_COMMANDS, NUM_HISTORY_FRAMES, EgoStatus
from model.worlddrive import PlanOutput, WorldDrive
from service.plan.batcher import BatchStats
from service.render import render_candidates
from service.schemas.plan import MAX_K, SUB_SCORE_NAMES, PlanResponse
from service.uploads import decode_frames, decode_image, resize_frames


@dataclass(frozen=True)
class PlanUpload:
    """A parsed request: the frames' encoded bytes (oldest first) and the validated fields."""

    frames: list[bytes]
    ego_status: EgoStatus
    k: int


@dataclass(frozen=True)
class PlanInput:
    """One decoded request, ready to batch."""

    frames: torch.Tensor  # (NUM_HISTORY_FRAMES, 3, H, W) float32 in [-1, 1] at the planner's size
    ego_status: np.ndarray  # (EGO_STATUS_DIM,) float32, EgoStatus.to_vector()
    k: int
    current_frame: np.ndarray  # the t = 0 frame as uploaded, RGB uint8 (H, W, 3), for ?render=png


@dataclass(frozen=True)
class PlanBatch:
    """Requests stacked into the model's batched input."""

    frames: torch.Tensor  # (B, NUM_HISTORY_FRAMES, 3, H, W)
    ego_status: torch.Tensor  # (B, EGO_STATUS_DIM)
    k: list[int]  # each row's k


@dataclass(frozen=True)
class PlanResult:
    """One request's answer, cut from its batch's output."""

    trajectories: np.ndarray  # (k, NUM_POSES, 3) in planner-score order
    planner_scores: np.ndarray  # (k,)
    sub_scores: dict[str, np.ndarray]  # each (k,)
    rewards: np.ndarray  # (k,)
    selected: int  # the model's selection: the highest reward among these k
    timing_ms: dict[str, float]  # the batch's model stages


class PlanAPI:
    """A loaded model and the conversions between requests and its batched ``plan`` call."""

    def __init__(
        self,
        model: WorldDrive,
        checkpoint: Path | None,
        max_image_pixels: int,
        parallel_decode: bool = False,
    ) -> None:
        self.model = model
        self.checkpoint = checkpoint
        self.max_image_pixels = max_image_pixels
        # Decodes half of each request's frames beside the request's own thread (settings.parallel_decode).
        self._decode_helper = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="plan-decode") if parallel_decode else None
        )

    @property
    def preset(self) -> str:
        return str(self.model.config.preset)

    @property
    def image_size(self) -> tuple[int, int]:
        height, width = self.model.planner_image_size
        return int(height), int(width)

    @property
    def max_batch_size(self) -> int:
        return int(self.model.max_plan_batch)

    def close(self) -> None:
        if self._decode_helper is not None:
            self._decode_helper.shutdown(wait=False)  # decodes already queued still finish

    # ----------------------------------------------------------------- 1. decode_request
    def decode_request(self, upload: PlanUpload) -> PlanInput:
        """Decode, resize and normalise the frames (blocking: run it in a worker thread)."""
        images = decode_frames(
            upload.frames, "frames", self.max_image_pixels, self.image_size, self._decode_helper
        )
        return self._input(images, upload.ego_status, upload.k)

    def decode_frame(self, blob: bytes, field: str, expected_size: tuple[int, int] | None) -> np.ndarray:
        """One frame (a stream's tick) decoded and resized to the model's resolution, exactly as each
        of ``decode_request``'s four; ``expected_size`` (H, W): the size it must have as uploaded."""
        image = decode_image(blob, field, self.max_image_pixels, self.image_size, expected_size)
        return resize_frames([image], self.image_size)[0]

    def input_from_frames(self, frames: Sequence[np.ndarray], ego_status: EgoStatus, k: int) -> PlanInput:
        """A request from four frames already at the model's resolution (a stream's window)."""
        frames_t = self.model.prepare_frames(list(frames), self.image_size)
        return PlanInput(frames_t, ego_status.to_vector(), k, frames[-1])

    def _input(self, images: Sequence[np.ndarray], ego_status: EgoStatus, k: int) -> PlanInput:
        resized = resize_frames(images, self.image_size)
        frames = self.model.prepare_frames(list(resized), self.image_size)  # normalise (already at size)
        return PlanInput(frames, ego_status.to_vector(), k, images[-1])

    def example_input(self, seed: int, k: int = MAX_K) -> PlanInput:
        """A random but valid request (warm-up and calibration)."""
        rng = np.random.default_rng(seed)
        height, width = self.image_size
        images = [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(NUM_HISTORY_FRAMES)]
        ego = EgoStatus(
            (float(rng.uniform(0, 15)), 0.0), (float(rng.uniform(-1, 1)), 0.0), DRIVING_COMMANDS[seed % 4]
        )
        return self._input(images, ego, k)

    # ----------------------------------------------------------------- 2. batch / predict / unbatch
    def run_batch(self, inputs: Sequence[PlanInput]) -> list[PlanResult]:
        """The micro-batcher's function: one forward pass for the whole batch, one result per input."""
        return self.unbatch(self.predict(self.batch(inputs)), inputs)

    def batch(self, inputs: Sequence[PlanInput]) -> PlanBatch:
        frames = torch.stack([item.frames for item in inputs])
        ego = torch.from_numpy(np.stack([item.ego_status for item in inputs]).astype(np.float32))
        return PlanBatch(frames, ego, [item.k for item in inputs])

    def predict(self, batch: PlanBatch) -> PlanOutput:
        return self.model.plan(batch.frames, batch.ego_status, batch.k)

    def unbatch(self, output: PlanOutput, inputs: Sequence[PlanInput]) -> list[PlanResult]:
        """Each row's first k candidates and the model's selection among them (``WorldDrive.plan``
        selects within each row's own k)."""
        if output.trajectories.shape[0] != len(inputs):
            raise RuntimeError(f"the model returned {output.trajectories.shape[0]} rows for {len(inputs)}")
        trajectories = output.trajectories.float().numpy()
        planner_scores = output.planner_scores.float().numpy()
        rewards = output.rewards.float().numpy()
        sub_scores = {name: output.sub_scores[name].float().numpy() for name in SUB_SCORE_NAMES}
        timing = {name: float(value) for name, value in output.timing_ms.items()}
        return [
            PlanResult(
                trajectories=trajectories[row, : item.k],
                planner_scores=planner_scores[row, : item.k],
                sub_scores={name: values[row, : item.k] for name, values in sub_scores.items()},
                rewards=rewards[row, : item.k],
                selected=int(output.selected[row]),
                timing_ms=timing,
            )
            for row, item in enumerate(inputs)
        ]

    # ----------------------------------------------------------------- 3. encode_response
    def encode_response(
        self, result: PlanResult, stats: BatchStats, decode_s: float, arrival: float
    ) -> PlanResponse:
        """The JSON answer; ``arrival`` (monotonic) is the handler's entry, for ``server_total``."""
        poses = np.round(result.trajectories.astype(np.float64), 4).tolist()
        rewards = result.rewards.astype(np.float64).round(5).tolist()
        planner_scores = result.planner_scores.astype(np.float64).round(5).tolist()
        sub_scores = {
            name: result.sub_scores[name].astype(np.float64).round(5).tolist() for name in SUB_SCORE_NAMES
        }
        timing_ms = {
            "decode": round(1000 * decode_s, 3),
            "queue_wait": round(1000 * stats.queue_wait_s, 3),
            **{name: round(value, 3) for name, value in result.timing_ms.items() if name != "total"},
            "model": round(1000 * stats.exec_s, 3),
        }
        timing_ms["server_total"] = round(1000 * (time.monotonic() - arrival), 3)
        return PlanResponse.model_validate(
            {
                "trajectory": {"poses": poses[result.selected]},
                "selected": result.selected,
                "candidates": [
                    {
                        "poses": poses[i],
                        "reward": rewards[i],
                        "planner_score": planner_scores[i],
                        "scores": {name: sub_scores[name][i] for name in SUB_SCORE_NAMES},
                    }
                    for i in range(len(poses))
                ],
                "timing_ms": timing_ms,
                "batch_size": stats.batch_size,
                "model": {
                    "preset": self.preset,
                    "checkpoint": None if self.checkpoint is None else str(self.checkpoint),
                },
            }
        )

    def render_png(self, item: PlanInput, result: PlanResult) -> bytes:
        """The current frame with the candidates drawn (blocking: run it in a worker thread)."""
        return render_candidates(item.current_frame, result.trajectories, result.selected)
