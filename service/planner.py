"""The planning engine behind ``/plan``: the loaded WorldDrive model, its micro-batcher, and the
lifespan component that loads, warms up and drains them.

``PlanEngine.run_batch`` is the batcher's ``run_batch``: it stacks the requests' prepared frames and
ego vectors, runs ``WorldDrive.plan`` once with the largest ``k`` asked for in the batch and slices
each request's top ``k`` (candidates come ranked by planner score, so the slice is what a run with
that ``k`` returns, as the rewarder scores each candidate on its own; the selection, argmax of the
reward, is re-taken within the slice).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.batcher import BatchCostModel, BatchStats, MicroBatcher, RecentTimes
from service.loop_lag import LoopLagMonitor
from service.metrics import PlanMetrics
from service.request_ids import current_request_id
from service.schemas import MAX_K, SUB_SCORE_NAMES
from worlddrive.loading import load_model
from worlddrive.settings import Settings

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanInput:
    """One validated request, ready to batch."""

    frames: Any  # torch.Tensor (NUM_HISTORY_FRAMES, 3, H, W) in [-1, 1]
    ego_status: np.ndarray  # (8,) float32, model.types.EgoStatus.to_vector()
    k: int


@dataclass(frozen=True)
class PlanResult:
    """One request's answer, sliced from its batch."""

    trajectories: np.ndarray  # (k, NUM_POSES, 3)
    planner_scores: np.ndarray  # (k,)
    sub_scores: dict[str, np.ndarray]  # each (k,)
    rewards: np.ndarray  # (k,)
    selected: int
    timing_ms: dict[str, float]  # the batch's model stages


class PlanEngine:
    """A loaded model plus the conversions between requests and its batched ``plan`` call."""

    def __init__(self, model: Any, checkpoint: Path | None) -> None:
        self.model = model
        self.checkpoint = checkpoint

    @classmethod
    def load(cls, settings: Settings) -> PlanEngine:
        """Load the configured checkpoint, the shipped one, or (with a warning) a random-init preset."""
        checkpoint = settings.resolved_checkpoint()
        return cls(load_model(checkpoint, settings.preset, settings.seed), checkpoint)

    @property
    def preset(self) -> str:
        return str(self.model.config.preset)

    @property
    def image_size(self) -> tuple[int, int]:
        height, width = self.model.planner_image_size
        return int(height), int(width)

    @property
    def max_batch(self) -> int:
        return int(self.model.max_plan_batch)

    def prepare(self, images: Sequence[np.ndarray]) -> Any:
        """Resize and normalise decoded RGB frames into the model's (4, 3, H, W) tensor."""
        return self.model.prepare_frames(images, self.image_size)

    def example_input(self, seed: int, k: int = MAX_K) -> PlanInput:
        """A random but valid request (warm-up and calibration)."""
        from model.types import DRIVING_COMMANDS, NUM_HISTORY_FRAMES, EgoStatus

        rng = np.random.default_rng(seed)
        height, width = self.image_size
        images = [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(NUM_HISTORY_FRAMES)]
        ego = EgoStatus(
            (float(rng.uniform(0, 15)), 0.0), (float(rng.uniform(-1, 1)), 0.0), DRIVING_COMMANDS[seed % 4]
        )
        return PlanInput(self.prepare(images), ego.to_vector(), k)

    def run_batch(self, inputs: Sequence[PlanInput]) -> list[PlanResult]:
        """Plan a whole batch in one forward pass; one result per input, in order."""
        import torch

        k_max = max(item.k for item in inputs)
        frames = torch.stack([item.frames for item in inputs])
        ego = torch.from_numpy(np.stack([item.ego_status for item in inputs]).astype(np.float32))
        with torch.inference_mode():
            out = self.model.plan(frames, ego, k_max)
        trajectories = out.trajectories.float().cpu().numpy()
        planner_scores = out.planner_scores.float().cpu().numpy()
        rewards = out.rewards.float().cpu().numpy()
        sub_scores = {name: out.sub_scores[name].float().cpu().numpy() for name in SUB_SCORE_NAMES}
        timing = {name: float(value) for name, value in out.timing_ms.items()}
        results = []
        for row, item in enumerate(inputs):
            k = item.k
            chosen = int(np.argmax(rewards[row, :k]))  # the model's rule (argmax reward) within the slice
            results.append(
                PlanResult(
                    trajectories=trajectories[row, :k],
                    planner_scores=planner_scores[row, :k],
                    sub_scores={name: values[row, :k] for name, values in sub_scores.items()},
                    rewards=rewards[row, :k],
                    selected=chosen,
                    timing_ms=timing,
                )
            )
        return results


class PlanService:
    """Lifespan component: loads the engine, warms every batch size, runs the batcher, drains it."""

    name = "planner"

    def __init__(self, settings: Settings, metrics: PlanMetrics, model: Any | None = None) -> None:
        if settings.default_k > MAX_K:
            raise ValueError(f"WORLDDRIVE_DEFAULT_K={settings.default_k} is above the largest k, {MAX_K}")
        self.settings = settings
        self.metrics = metrics
        self._preloaded_model = model
        self.engine: PlanEngine | None = None
        self.batcher: MicroBatcher[PlanInput, PlanResult] | None = None
        self.warmed_up = False
        self.load_seconds: float | None = None
        # Handler entry to submit (body, parsing, decoding): the entry check's finish prediction
        # starts that much later, so a request that submit would refuse is refused before its body
        # is read, not after.
        self.prepare_time = RecentTimes(window=63, quantile=0.5)
        self._preparing = 0  # admitted requests not yet submitted (event loop only): they queue first
        self.loop_lag = LoopLagMonitor(on_change=metrics.loop_lag.set)
        # Decodes half of each request's frames beside the request's own thread (settings.parallel_decode).
        self.decode_helper: ThreadPoolExecutor | None = None

    async def start(self) -> None:
        began = time.perf_counter()
        await asyncio.to_thread(self._load_and_warm)
        assert self.batcher is not None
        self.batcher.start()
        if self.settings.parallel_decode:
            self.decode_helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix="plan-decode")
        if self.settings.loop_lag_shedding:
            self.loop_lag.start()
        self.load_seconds = time.perf_counter() - began
        self.metrics.model_ready.set(1)
        log.info(
            "planner ready in %.1f s: %d worker(s), batch <= %d, cost model (ms) %s",
            self.load_seconds,
            self.batcher.workers,
            self.batcher.max_batch_size,
            {n: round(1000 * s, 2) for n, s in self.batcher.cost.snapshot().items()},
        )

    def _load_and_warm(self) -> None:
        import torch

        from model.worlddrive import fast_bf16

        torch.set_num_threads(self.settings.torch_threads)
        if self._preloaded_model is not None:  # the caller loaded it: only an explicit checkpoint is reported
            self.engine = PlanEngine(self._preloaded_model, self.settings.checkpoint)
        else:
            self.engine = PlanEngine.load(self.settings)
        engine = self.engine
        bf16 = self.settings.autocast_bf16
        engine.model.set_autocast(fast_bf16(engine.model.device) if bf16 == "auto" else bf16)
        max_batch = self.settings.max_batch_size or engine.max_batch
        if self.settings.plan_torchscript and engine.model.device.type == "cpu":
            engine.model.trace_plan(range(1, max_batch + 1))
        self.batcher = MicroBatcher(
            engine.run_batch,
            max_batch_size=max_batch,
            max_wait_s=self.settings.max_batch_wait_ms / 1000,
            max_queue_size=self.settings.max_queue_size,
            observer=self.metrics,
            cost_model=BatchCostModel(quantile=self.settings.admission_quantile),
            name="plan-batcher",
            workers=self.settings.plan_workers,
            worker_nice=self.settings.plan_worker_nice,
        )
        if self.settings.warmup:
            examples = [engine.example_input(seed) for seed in range(max_batch)]
            self.batcher.calibrate(lambda i: examples[i], repeats=3)
        self.warmed_up = True

    async def stop(self) -> None:
        self.metrics.model_ready.set(0)
        await self.loop_lag.stop()
        if self.batcher is not None:
            await asyncio.to_thread(self.batcher.stop, self.settings.drain_timeout_s)
        if self.decode_helper is not None:
            self.decode_helper.shutdown(wait=False)  # decodes already queued still finish

    def readiness(self) -> tuple[bool, str]:
        if self.engine is None:
            return False, "model not loaded"
        if not self.warmed_up:
            return False, "warming up"
        if self.batcher is None or not self.batcher.alive:
            return False, "batcher not running"
        if not self.batcher.accepting:
            return False, "draining"
        return True, "ok"

    def check_admission(self, deadline: float) -> None:
        """Raise ``service.batcher.Rejected`` at once if a request with ``deadline``, arriving now,
        would be refused once prepared: it queues after the requests being prepared, one recent
        median preparation time from now."""
        if self.batcher is None:
            from service.batcher import REJECT_NOT_ACCEPTING, Rejected

            raise Rejected(REJECT_NOT_ACCEPTING, "the model is still loading")
        self.batcher.check_admission(deadline, lead_s=self.prepare_time.estimate(), ahead=self._preparing)

    @contextlib.contextmanager
    def preparing(self, arrival: float) -> Iterator[None]:
        """Wrap a request's preparation (body, parsing, decoding) after its admission check."""
        self._preparing += 1
        try:
            yield
            self.prepare_time.observe(time.monotonic() - arrival)
        finally:
            self._preparing -= 1

    async def submit(self, item: PlanInput, deadline: float) -> tuple[PlanResult, BatchStats]:
        """Queue one request; raises ``service.batcher.Rejected`` when it cannot be served in time."""
        if self.batcher is None:
            from service.batcher import REJECT_NOT_ACCEPTING, Rejected

            raise Rejected(REJECT_NOT_ACCEPTING, "the model is still loading")
        return await self.batcher.submit(item, deadline, label=current_request_id())
