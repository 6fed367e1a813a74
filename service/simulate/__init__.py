"""``/simulate``'s lifespan component (:class:`SimulationJobs`: the job queue, its health and gauges, the
embedded worker); the routes are ``service.routes.simulate``, the models ``service.schemas.simulate``."""

from service.simulate.component import SimulationJobs

__all__ = ["SimulationJobs"]
