"""The ``/plan`` lifespan component: loads the model, chooses what runs its networks
(``WORLDDRIVE_PLAN_RUNTIME``, :mod:`model.export.runtimes`), warms every batch size up, runs the
micro-batcher, admits or sheds requests, and drains on shutdown.

:class:`PlanService` is what the route holds (``service.deps.PlanServiceDep``). Its request steps, in
the route's order: :meth:`admit` (before the body is read: 503 at once when the request could not be
served in time), :meth:`preparing` around the body's parsing and :meth:`decode` (the thread pool),
:meth:`submit` (the micro-batcher, which runs ``PlanAPI.run_batch``), then :meth:`encode` (or
:meth:`render_png`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Iterator
from pathlib import Path

import torch
from starlette.concurrency import run_in_threadpool

from model.export import runtimes
from model.export.runtimes import RuntimeChoice
from model.worlddrive import WorldDrive, fast_bf16
from service.loop_lag import LoopLagMonitor
from service.plan.api import PlanAPI, PlanInput, PlanResult, PlanUpload
from service.plan.batcher import REJECT_NOT_ACCEPTING, BatchStats, MicroBatcher, Rejected
from service.plan.cost import BatchCostModel, RecentTimes
from service.plan.metrics import PlanMetrics
from service.request_ids import current_request_id
from service.schemas.plan import MAX_K, PlanResponse
from worlddrive.loading import load_model, resolve_device, resolve_export_root
from worlddrive.settings import Settings

log = logging.getLogger(__name__)


class PlanService:
    """Lifespan component of ``/plan`` (``plan`` in ``/readyz``)."""

    name = "plan"

    def __init__(self, settings: Settings, metrics: PlanMetrics, model: WorldDrive | None = None) -> None:
        if settings.default_k > MAX_K:
            raise ValueError(f"WORLDDRIVE_DEFAULT_K={settings.default_k} is above the largest k, {MAX_K}")
        self.settings = settings
        self.metrics = metrics
        self._preloaded_model = model
        self.api: PlanAPI | None = None
        self.batcher: MicroBatcher[PlanInput, PlanResult] | None = None
        self.warmed_up = False
        self.runtime_choice: RuntimeChoice | None = None  # what runs the networks (choose_runtime)
        self.export_root: Path | None = None
        self.load_seconds: float | None = None
        # Handler entry to submit (body, parsing, decoding): the entry check's finish prediction
        # starts that much later, so a request that submit would refuse is refused before its body
        # is read, not after.
        self.prepare_time = RecentTimes(window=63, quantile=0.5)
        self._preparing = 0  # admitted requests not yet submitted (event loop only): they queue first
        self.loop_lag = LoopLagMonitor(on_change=metrics.loop_lag.set)

    # ----------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        began = time.perf_counter()
        await asyncio.to_thread(self._load_and_warm)
        assert self.batcher is not None
        self.batcher.start()
        if self.settings.loop_lag_shedding:
            self.loop_lag.start()
        self.load_seconds = time.perf_counter() - began
        self.metrics.model_ready.set(1)
        log.info(
            "plan ready in %.1f s on %s: %d worker(s), batch <= %d, cost model (ms) %s",
            self.load_seconds,
            self.runtime_choice.name if self.runtime_choice is not None else "?",
            self.batcher.workers,
            self.batcher.max_batch_size,
            {n: round(1000 * s, 2) for n, s in self.batcher.cost.snapshot().items()},
        )

    def _load_and_warm(self) -> None:
        settings = self.settings
        torch.set_num_threads(settings.torch_threads)
        if self._preloaded_model is not None:  # the caller loaded it: only an explicit checkpoint is reported
            model, checkpoint = self._preloaded_model, settings.checkpoint
        else:
            checkpoint = settings.resolved_checkpoint()
            device = resolve_device(settings.device)
            model = load_model(checkpoint, settings.preset, settings.seed, device=device)
        bf16 = settings.autocast_bf16
        model.set_autocast(fast_bf16(model.device) if bf16 == "auto" else bf16)
        api = PlanAPI(model, checkpoint, settings.max_image_pixels, settings.parallel_decode)
        max_batch = settings.max_batch_size or api.max_batch_size
        self.api = api
        # Before the calibration: the learnt batch times are the chosen runtime's.
        self.runtime_choice = self._choose_runtime(model, checkpoint, max_batch)
        if settings.plan_compile and model.device.type == "cuda":
            log.info("torch.compile of the plan path (WORLDDRIVE_PLAN_COMPILE): the warm-up compiles")
            model.compile_plan()
        self.batcher = MicroBatcher(
            api.run_batch,
            max_batch_size=max_batch,
            max_wait_s=settings.max_batch_wait_ms / 1000,
            max_queue_size=settings.max_queue_size,
            observer=self.metrics,
            cost_model=BatchCostModel(quantile=settings.admission_quantile),
            name="plan-batcher",
            workers=settings.plan_workers,
            worker_nice=settings.plan_worker_nice,
        )
        if settings.warmup:
            examples = [api.example_input(seed) for seed in range(max_batch)]
            self.batcher.calibrate(lambda i: examples[i], repeats=3)
        self.warmed_up = True

    def _choose_runtime(self, model: WorldDrive, checkpoint: Path | None, max_batch: int) -> RuntimeChoice:
        """Build, check and time the candidates of ``WORLDDRIVE_PLAN_RUNTIME`` on this machine and attach
        the choice (:func:`model.export.runtimes.choose_runtime`; torch when every candidate fails)."""
        settings = self.settings
        on_cpu = model.device.type == "cpu"
        torchscript = settings.plan_torchscript and on_cpu
        candidates = runtimes.candidates_for(settings.plan_runtime, torchscript=torchscript)
        if not on_cpu:  # the exports run on the CPU only (no CUDA provider): eager PyTorch on a GPU
            candidates = [name for name in candidates if name not in runtimes.EXPORTED]
        if any(name in runtimes.EXPORTED for name in candidates):
            self.export_root = resolve_export_root(settings, model, checkpoint)
        log.info(
            "choosing the plan runtime (WORLDDRIVE_PLAN_RUNTIME=%s): candidates %s, exports in %s",
            settings.plan_runtime,
            ", ".join(candidates),
            self.export_root,
        )
        choice = runtimes.choose_runtime(
            model,
            candidates,
            batch_sizes=range(1, max_batch + 1),
            threads=settings.torch_threads,
            export_root=self.export_root,
            log_fn=log.info,
        )
        if settings.plan_runtime != "auto" and choice.name != settings.plan_runtime:
            report = next(c for c in choice.candidates if c.name == settings.plan_runtime)
            log.warning(
                "WORLDDRIVE_PLAN_RUNTIME=%s is not serving (%s: %s); /plan runs on %s",
                settings.plan_runtime,
                report.status,
                report.reason,
                choice.name,
            )
        runtimes.attach(model, choice.runtime)
        return choice

    def runtime_info(self) -> dict[str, object] | None:
        """The plan runtime's choice for ``/info``: the setting, the export root, ``choice.to_dict()``."""
        if self.runtime_choice is None:
            return None
        return {
            "setting": self.settings.plan_runtime,
            "export_root": str(self.export_root) if self.export_root is not None else None,
            **self.runtime_choice.to_dict(),
        }

    async def stop(self) -> None:
        self.metrics.model_ready.set(0)
        await self.loop_lag.stop()
        if self.batcher is not None:
            await asyncio.to_thread(self.batcher.stop, self.settings.drain_timeout_s)
        if self.api is not None:
            self.api.close()
            if self.runtime_choice is not None and self.api.model.plan_runtime is self.runtime_choice.runtime:
                runtimes.attach(self.api.model, None)  # a caller's model goes back as it came

    def readiness(self) -> tuple[bool, str]:
        if self.api is None:
            return False, "model not loaded"
        if self.runtime_choice is None:
            return False, "choosing the plan runtime"
        if not self.warmed_up:
            return False, "warming up"
        if self.batcher is None or not self.batcher.alive:
            return False, "batcher not running"
        if not self.batcher.accepting:
            return False, "draining"
        return True, "ok"

    # ----------------------------------------------------------------- a request's steps
    def admit(self, arrival: float, deadline_ms: float | None) -> float:
        """The request's deadline (monotonic): the latency budget from ``arrival``, which a client's
        ``deadline_ms`` may only shorten, less the response margin and the event loop's recent lag
        (on a saturated CPU the handler starts late, and that wait counts too). Raises
        :class:`Rejected` at once if the request would be refused once prepared."""
        settings = self.settings
        budget_ms = settings.latency_budget_ms
        if deadline_ms is not None:
            budget_ms = min(deadline_ms, budget_ms)
        deadline = arrival + (budget_ms - settings.response_margin_ms) / 1000 - self.loop_lag.current()
        self.check_admission(deadline)
        return deadline

    def check_admission(self, deadline: float) -> None:
        """Raise :class:`Rejected` if a request with ``deadline``, arriving now, would be refused once
        prepared: it queues after the requests being prepared, one recent median preparation from now."""
        if self.batcher is None:
            raise Rejected(REJECT_NOT_ACCEPTING, "the model is still loading")
        self.batcher.check_admission(deadline, lead_s=self.prepare_time.estimate(), ahead=self._preparing)

    @contextlib.contextmanager
    def preparing(self, arrival: float) -> Iterator[None]:
        """Around a request's preparation (body, parsing, decoding) after its admission."""
        self._preparing += 1
        try:
            yield
            self.prepare_time.observe(time.monotonic() - arrival)
        finally:
            self._preparing -= 1

    async def decode(self, upload: PlanUpload) -> tuple[PlanInput, float]:
        """``PlanAPI.decode_request`` in the thread pool; returns the input and the seconds it took."""
        api = self._api()
        began = time.monotonic()
        item = await run_in_threadpool(api.decode_request, upload)
        decode_s = time.monotonic() - began
        self.metrics.decode.observe(decode_s)
        return item, decode_s

    async def submit(self, item: PlanInput, deadline: float) -> tuple[PlanResult, BatchStats]:
        """Queue one request; raises :class:`Rejected` when it cannot be served in time."""
        if self.batcher is None:
            raise Rejected(REJECT_NOT_ACCEPTING, "the model is still loading")
        return await self.batcher.submit(item, deadline, label=current_request_id())

    def encode(self, result: PlanResult, stats: BatchStats, decode_s: float, arrival: float) -> PlanResponse:
        """``PlanAPI.encode_response``: the JSON answer's model."""
        return self._api().encode_response(result, stats, decode_s, arrival)

    async def render_png(self, item: PlanInput, result: PlanResult) -> bytes:
        """``PlanAPI.render_png`` in the thread pool: the current frame with the candidates drawn."""
        return await run_in_threadpool(self._api().render_png, item, result)

    def _api(self) -> PlanAPI:
        if self.api is None:
            raise Rejected(REJECT_NOT_ACCEPTING, "the model is still loading")
        return self.api
