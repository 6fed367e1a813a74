"""FastAPI dependencies: the app's parts as annotated parameters of the route handlers.

``create_app`` puts each part on ``app.state`` once; these are the only readers, so a handler names
what it needs (``plans: PlanServiceDep``) instead of reaching into the request's app.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from prometheus_client import CollectorRegistry

from service.auth import scope_tenant
from service.lifecycle import Components
from service.plan.service import PlanService
from service.quotas import TenantLimits
from service.simulate.component import SimulationJobs
from service.streams import StreamService
from service.tenants import ANONYMOUS_TENANT, Tenant
from worlddrive.settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_plan_service(request: Request) -> PlanService:
    return request.app.state.plan_service


def get_stream_service(request: Request) -> StreamService:
    return request.app.state.streams


def get_simulation_jobs(request: Request) -> SimulationJobs:
    return request.app.state.simulation


def get_components(request: Request) -> Components:
    return request.app.state.components


def get_metrics_registry(request: Request) -> CollectorRegistry:
    return request.app.state.metrics_registry


def get_tenant(request: Request) -> Tenant:
    """The request's tenant (``service.auth``); ``anonymous`` when no key was checked."""
    return scope_tenant(request.scope) or ANONYMOUS_TENANT


def get_tenant_limits(request: Request) -> TenantLimits:
    return request.app.state.tenant_limits


def limit_plan_rate(request: Request) -> None:
    """Route dependency of ``/plan``: a token of the tenant's bucket, or 429 (before the body is read)."""
    limits = get_tenant_limits(request)
    limits.check_rate(limits.plan, get_tenant(request).name, "/plan requests")


def limit_simulate_rate(request: Request) -> None:
    """Route dependency of ``POST /simulate``: as :func:`limit_plan_rate`, with its own bucket."""
    limits = get_tenant_limits(request)
    limits.check_rate(limits.simulate, get_tenant(request).name, "simulation requests")


SettingsDep = Annotated[Settings, Depends(get_settings)]
PlanServiceDep = Annotated[PlanService, Depends(get_plan_service)]
StreamServiceDep = Annotated[StreamService, Depends(get_stream_service)]
SimulationJobsDep = Annotated[SimulationJobs, Depends(get_simulation_jobs)]
ComponentsDep = Annotated[Components, Depends(get_components)]
MetricsRegistryDep = Annotated[CollectorRegistry, Depends(get_metrics_registry)]
TenantDep = Annotated[Tenant, Depends(get_tenant)]
TenantLimitsDep = Annotated[TenantLimits, Depends(get_tenant_limits)]
