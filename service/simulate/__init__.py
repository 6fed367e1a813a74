"""``/simulate``: future-video simulation as durable jobs (router + lifespan component)."""

from service.simulate.component import SimulationJobs
from service.simulate.routes import router

__all__ = ["SimulationJobs", "router"]
