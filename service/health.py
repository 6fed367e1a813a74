"""Probes and introspection: ``/healthz`` (liveness), ``/readyz`` (readiness), ``/metrics``, ``/info``."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from service.errors import error_responses
from service.metrics import export

router = APIRouter(tags=["operations"])


@router.get("/healthz", summary="Liveness: the process answers (checks nothing else)")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="Readiness: model loaded and warmed up, batcher alive, not draining",
    responses=error_responses(503),
)
async def readyz(request: Request) -> JSONResponse:
    components = request.app.state.components
    status = components.readiness()
    body = {
        "ready": all(ok for ok, _ in status.values()),
        "components": {name: {"ready": ok, "reason": reason} for name, (ok, reason) in status.items()},
    }
    return JSONResponse(body, status_code=200 if body["ready"] else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(request: Request) -> Response:
    payload, content_type = export(request.app.state.metrics_registry)
    return Response(payload, media_type=content_type)


@router.get("/info", summary="Model and non-secret effective settings")
async def info(request: Request) -> dict[str, object]:
    planner = request.app.state.planner
    engine = planner.engine
    batcher = planner.batcher
    return {
        "model": None
        if engine is None
        else {
            "preset": engine.preset,
            "checkpoint": str(engine.checkpoint) if engine.checkpoint is not None else None,
            "image_size": list(engine.image_size),
            "bf16": {"vae": engine.model.vae_bf16, "networks": engine.model.network_bf16},
            "torchscript_batch_sizes": []
            if engine.model.plan_graphs is None
            else engine.model.plan_graphs.batch_sizes,
        },
        "batching": None
        if batcher is None
        else {
            "max_batch_size": batcher.max_batch_size,
            "workers": batcher.workers,
            "max_wait_ms": 1000 * batcher.max_wait_s,
            "max_queue_size": batcher.max_queue_size,
            "batch_exec_ms": {str(n): round(1000 * s, 3) for n, s in batcher.cost.snapshot().items()},
        },
        "settings": request.app.state.settings.public_view(),
    }
