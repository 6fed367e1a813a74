"""The FastAPI application: ``create_app(settings)`` builds one service process.

What it assembles:

* two lifespan components (``service.lifecycle``), started in order before traffic and stopped in
  reverse after it: :class:`service.plan.service.PlanService` (loads the model, warms up, runs the
  ``/plan`` micro-batcher) and :class:`service.simulate.SimulationJobs` (the ``/simulate`` job queue
  and its embedded worker); ``/readyz`` reports both;
* one router per resource (``service.routes``): plan, streams (per-vehicle frame histories,
  ``service.streams``), simulate, health (probes, metrics, info) and web (the browser page); handlers
  get the components through ``service.deps``;
* the error handlers (``service.errors``: one JSON error format for every path), the body-size limit,
  the optional API keys and the tenants they name (``service.auth``, ``service.tenants``; every route
  but the probes and the page's files), the per-tenant limits (``service.quotas``), the access log
  (``service.access_log``) and the request IDs (outermost, so every answer carries one);
* the OpenAPI document, with the request-body models that the routes parse themselves (they read the
  body only after admission control) and the bounds that depend on the settings.
"""

from __future__ import annotations

import gc
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel
from pydantic.json_schema import JsonSchemaMode, models_json_schema

from model.worlddrive import WorldDrive
from service.access_log import AccessLogMiddleware
from service.auth import PUBLIC_PATHS, ApiKeyMiddleware
from service.errors import MethodTable, install_error_handlers
from service.lifecycle import Components
from service.limits import BodyLimitMiddleware
from service.metrics import new_registry
from service.plan.metrics import PlanMetrics
from service.plan.service import PlanService
from service.quotas import PLAN_RATE, SIMULATE_RATE, RateLimiter, TenantLimits
from service.request_ids import add_request_ids
from service.routes import health, plan, simulate, streams, web
from service.schemas.errors import DESCRIPTIONS
from service.schemas.simulate import document_max_steps
from service.simulate import SimulationJobs
from service.streams import StreamService
from service.tenants import DEFAULT_NAME_KEY, KeySource
from worlddrive.settings import Settings

API_TITLE = "WorldDrive"
API_VERSION = "0.1.0"
COMPONENT_REF = "#/components/schemas/{model}"


def create_app(settings: Settings | None = None, *, model: WorldDrive | None = None) -> FastAPI:
    """Build the app. ``model``: an already loaded ``WorldDrive`` to serve instead of loading one."""
    settings = settings or Settings()
    registry = new_registry()
    keys = _key_source(settings)  # a bad key entry stops the start here, saying where
    plan_service = PlanService(settings, PlanMetrics(registry), model=model)
    simulation = SimulationJobs(settings, registry, plan_service, tenant_names=keys.tenant_names)
    components = Components([plan_service, simulation])  # the plan component loads the model first

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        await components.start()
        # A full (generation 2) collection walks every object, with the GIL held, stalling every
        # request in flight; the model, the app and the warm-up leave hundreds of thousands. Frozen,
        # they are skipped; what requests allocate later is still collected.
        gc.freeze()
        try:
            yield
        finally:
            await components.stop()

    app = FastAPI(
        title=API_TITLE,
        version=API_VERSION,
        summary="World-model planning: ranked trajectories from camera frames, within a 53 ms budget.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.components = components
    app.state.metrics_registry = registry
    app.state.plan_service = plan_service
    app.state.simulation = simulation
    app.state.streams = StreamService(settings, registry)
    app.state.keys = keys
    app.state.tenant_limits = TenantLimits(
        registry,
        plan=RateLimiter(PLAN_RATE, settings.tenant_plan_rate, settings.tenant_plan_burst),
        simulate=RateLimiter(SIMULATE_RATE, settings.tenant_simulate_rate, settings.tenant_simulate_burst),
        max_queued_jobs=settings.tenant_max_queued_jobs,
    )
    routers = (health.router, plan.router, streams.router, simulate.router, web.router)
    for router in routers:
        app.include_router(router)
    install_error_handlers(app, MethodTable([*app.routes, *(r for router in routers for r in router.routes)]))

    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    # Unauthenticated requests are refused before anything else; every other one gets its tenant.
    app.add_middleware(ApiKeyMiddleware, keys=keys, public_paths=PUBLIC_PATHS | web.PUBLIC_PATHS)
    app.add_middleware(AccessLogMiddleware, registry=registry, log_requests=settings.access_log)
    add_request_ids(app)  # outermost of all: every answer, 401 and 413 included, has an X-Request-ID
    app.openapi = lambda: _openapi(app, settings, keys.enabled)  # type: ignore[method-assign]
    return app


def _key_source(settings: Settings) -> KeySource:
    """The API keys of the settings (``service.tenants``)."""
    name_key = settings.tenant_name_key
    return KeySource(
        (key.get_secret_value() for key in settings.api_keys),
        settings.api_keys_file,
        name_key.get_secret_value().encode() if name_key is not None else DEFAULT_NAME_KEY,
    )


def _openapi(app: FastAPI, settings: Settings, api_keys: bool) -> dict[str, Any]:
    """The generated schema, plus the request-body models the routes reference (they parse their
    bodies themselves) and the bounds that are settings."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    models: list[tuple[type[BaseModel], JsonSchemaMode]] = [
        (model, "validation")
        for model in (*plan.REQUEST_MODELS, *streams.REQUEST_MODELS, *simulate.REQUEST_MODELS)
    ]
    _, definitions = models_json_schema(models, ref_template=COMPONENT_REF)
    components.update(definitions.get("$defs", {}))
    document_max_steps(schema, settings.simulation_max_steps)
    _document_validation_errors(schema)
    if api_keys:
        _document_api_keys(schema)
    app.openapi_schema = schema
    return schema


def _document_api_keys(schema: dict[str, Any]) -> None:
    """Every operation needs a bearer key (a 401 without one) but the probes, which need none."""
    schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
    schema["security"] = [{"bearer": []}]
    unauthorized = {
        "description": DESCRIPTIONS[401],
        "content": {"application/json": {"schema": {"$ref": COMPONENT_REF.format(model="ErrorResponse")}}},
    }
    for path, operations in schema["paths"].items():
        for operation in operations.values():
            if path in PUBLIC_PATHS:
                operation["security"] = []
            else:
                operation.setdefault("responses", {}).setdefault("401", unauthorized)


def _document_validation_errors(schema: dict[str, Any]) -> None:
    """FastAPI documents its own 422 body (``HTTPValidationError``) on every route with parameters;
    this service answers every 422 in its one error format (``ErrorResponse``), so say that."""
    error = {"application/json": {"schema": {"$ref": COMPONENT_REF.format(model="ErrorResponse")}}}
    for operations in schema["paths"].values():
        for operation in operations.values():
            response = operation.get("responses", {}).get("422")
            if response is not None and "HTTPValidationError" in str(response):
                operation["responses"]["422"] = {"description": DESCRIPTIONS[422], "content": error}
    for name in ("HTTPValidationError", "ValidationError"):
        schema["components"]["schemas"].pop(name, None)
