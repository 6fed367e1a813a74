"""The FastAPI application factory.

HOW TO PLUG IN A PART (e.g. the simulation jobs): in ``create_app`` below, at the marked place,

    from service.simulate import SimulationJobs, router as simulate_router   # your module
    components.add(SimulationJobs(settings, registry, planner))               # a lifespan component
    app.include_router(simulate_router)

A component (see ``service.lifecycle.Component``) has ``name``, ``async start()``, ``async stop()``
and ``readiness() -> (ready, reason)``: the lifespan starts components in order (the planner first,
so ``planner.engine.model`` is loaded when yours starts), ``/readyz`` reports every one, shutdown
stops them in reverse order. What you reuse:

* settings: ``service.settings.Settings`` (add your ``WORLDDRIVE_*`` fields there); ``app.state.settings``;
* uploads: ``service.uploads`` (multipart ``frames`` files, base64 frames, decoding, 415/400/422);
* errors: ``service.errors.ApiError`` / ``invalid_input`` / ``error_responses`` (the one JSON format);
* auth: nothing to do, ``service.auth.ApiKeyMiddleware`` guards every route but /healthz and /readyz;
* metrics: register on ``registry`` (``app.state.metrics_registry``); ``/metrics`` exports it.
"""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service import health, plan
from service.auth import PUBLIC_PATHS, ApiKeyMiddleware
from service.errors import install_error_handlers
from service.lifecycle import Components
from service.limits import BodyLimitMiddleware
from service.metrics import PlanMetrics, new_registry
from service.planner import PlanService
from service.request_ids import add_request_ids
from service.schemas import PlanJsonRequest
from worlddrive.settings import Settings

log = logging.getLogger(__name__)

API_TITLE = "WorldDrive"
API_VERSION = "0.1.0"


def create_app(settings: Settings | None = None, *, model: Any | None = None) -> FastAPI:
    """Build the app. ``model``: an already loaded ``WorldDrive`` to serve instead of loading one."""
    settings = settings or Settings()
    registry = new_registry()
    planner = PlanService(settings, PlanMetrics(registry), model=model)
    components = Components([planner])

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        await components.start()
        # The model, the app and the warm-up leave ~440k objects that a full (generation 2) collection
        # would walk on every trigger: 155 ms with the GIL held, stalling every request in flight.
        # Frozen, they are skipped; what requests allocate later is still collected.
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
    app.state.planner = planner
    install_error_handlers(app)
    app.include_router(health.router)
    app.include_router(plan.router)

    # --- other parts plug in here (see the module docstring) ---
    from service.simulate import SimulationJobs
    from service.simulate import router as simulate_router

    simulation = SimulationJobs(settings, registry, planner)
    components.add(simulation)
    app.state.simulation = simulation
    app.include_router(simulate_router)

    from service.web import PUBLIC_PATHS as WEB_PUBLIC_PATHS
    from service.web import router as web_router

    app.include_router(web_router)  # the browser page at / and its helpers under /web/

    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    if settings.api_keys:  # unauthenticated requests are refused before anything else
        app.add_middleware(
            ApiKeyMiddleware, keys=settings.api_keys, public_paths=PUBLIC_PATHS | WEB_PUBLIC_PATHS
        )
    add_request_ids(app)  # outermost of all: every answer, 401 and 413 included, has an X-Request-ID
    app.openapi = lambda: _openapi(app, bool(settings.api_keys))  # type: ignore[method-assign]
    return app


def _openapi(app: FastAPI, with_api_keys: bool) -> dict[str, Any]:
    """The generated schema plus the models only referenced from hand-written request bodies."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    extra = PlanJsonRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    components.update(extra.pop("$defs", {}))
    components["PlanJsonRequest"] = extra
    if with_api_keys:
        schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
        schema["security"] = [{"bearer": []}]
    app.openapi_schema = schema
    return schema
