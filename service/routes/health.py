"""Probes and introspection: ``/healthz`` (liveness), ``/readyz`` (readiness), ``/metrics``, ``/info``."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from model.plan_graphs import PlanGraphs
from model.worlddrive import WorldDrive
from service.deps import ComponentsDep, MetricsRegistryDep, PlanServiceDep, SettingsDep
from service.metrics import export
from service.schemas.health import ReadinessResponse

router = APIRouter(tags=["operations"])


@router.get("/healthz", summary="Liveness: the process answers (checks nothing else)")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="Readiness: model loaded and warmed up, batcher alive, not draining",
    response_model=ReadinessResponse,
    responses={503: {"model": ReadinessResponse, "description": "not ready; `components` says why"}},
)
async def readyz(components: ComponentsDep) -> JSONResponse:
    status = components.readiness()
    body = ReadinessResponse.model_validate(
        {
            "ready": all(ok for ok, _ in status.values()),
            "components": {name: {"ready": ok, "reason": reason} for name, (ok, reason) in status.items()},
        }
    )
    return JSONResponse(body.model_dump(), status_code=200 if body.ready else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(registry: MetricsRegistryDep) -> Response:
    payload, content_type = export(registry)
    return Response(payload, media_type=content_type)


@router.get("/info", summary="Model and non-secret effective settings")
async def info(plans: PlanServiceDep, settings: SettingsDep) -> dict[str, object]:
    api, batcher = plans.api, plans.batcher
    model = None
    if api is not None:
        model = {
            "preset": api.preset,
            "checkpoint": str(api.checkpoint) if api.checkpoint is not None else None,
            "image_size": list(api.image_size),
            "bf16": {"vae": api.model.vae_bf16, "networks": api.model.network_bf16},
            "torchscript_batch_sizes": _torchscript_batch_sizes(api.model),
            # The choice of WORLDDRIVE_PLAN_RUNTIME: what serves, why, every candidate's outcome.
            "plan_runtime": plans.runtime_info(),
        }
    batching = None
    if batcher is not None:
        batching = {
            "max_batch_size": batcher.max_batch_size,
            "workers": batcher.workers,
            "max_wait_ms": 1000 * batcher.max_wait_s,
            "max_queue_size": batcher.max_queue_size,
            "batch_exec_ms": {str(n): round(1000 * s, 3) for n, s in batcher.cost.snapshot().items()},
        }
    return {"model": model, "batching": batching, "settings": settings.public_view()}


def _torchscript_batch_sizes(model: WorldDrive) -> list[int]:
    """The batch sizes that run as TorchScript graphs: the attached runtime's (``torchscript``, or a
    per-stage mix with a TorchScript part), else the model's own traced graphs."""
    runtime = model.plan_runtime
    parts = list(getattr(runtime, "parts", {}).values()) or [runtime]
    for part in parts:
        graphs = getattr(part, "graphs", None)
        if isinstance(graphs, PlanGraphs):
            return list(graphs.batch_sizes)
    return [] if model.plan_graphs is None else list(model.plan_graphs.batch_sizes)
