"""FastAPI dependencies: the app's parts as annotated parameters of the route handlers.

``create_app`` puts each part on ``app.state`` once; these are the only readers, so a handler names
what it needs (``plans: PlanServiceDep``) instead of reaching into the request's app.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from prometheus_client import CollectorRegistry

from service.lifecycle import Components
from service.plan.service import PlanService
from service.simulate.component import SimulationJobs
from worlddrive.settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_plan_service(request: Request) -> PlanService:
    return request.app.state.plan_service


def get_simulation_jobs(request: Request) -> SimulationJobs:
    return request.app.state.simulation


def get_components(request: Request) -> Components:
    return request.app.state.components


def get_metrics_registry(request: Request) -> CollectorRegistry:
    return request.app.state.metrics_registry


SettingsDep = Annotated[Settings, Depends(get_settings)]
PlanServiceDep = Annotated[PlanService, Depends(get_plan_service)]
SimulationJobsDep = Annotated[SimulationJobs, Depends(get_simulation_jobs)]
ComponentsDep = Annotated[Components, Depends(get_components)]
MetricsRegistryDep = Annotated[CollectorRegistry, Depends(get_metrics_registry)]
