"""Lifespan components: the parts of the service that start before traffic and stop after it.

A component has ``async start()``, ``async stop()`` and ``readiness() -> (ready, reason)``. The app's
lifespan starts them in order, ``/readyz`` is 200 only when every one is ready, and shutdown stops
them in reverse order after readiness has been dropped.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Protocol

log = logging.getLogger(__name__)


class Component(Protocol):
    name: str

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    def readiness(self) -> tuple[bool, str]:
        """(ready, reason); the reason says what is missing when not ready."""
        ...


class Components:
    """An ordered group of components with a readiness summary."""

    def __init__(self, components: Sequence[Component] = ()) -> None:
        self.items: list[Component] = list(components)
        self.started: list[Component] = []
        self.draining = False

    def add(self, component: Component) -> None:
        self.items.append(component)

    async def start(self) -> None:
        for component in self.items:
            log.info("starting %s", component.name)
            await component.start()
            self.started.append(component)

    async def stop(self) -> None:
        self.draining = True
        for component in reversed(self.started):
            log.info("stopping %s", component.name)
            try:
                await component.stop()
            except Exception:
                log.exception("stopping %s failed", component.name)
        self.started.clear()

    def readiness(self) -> dict[str, tuple[bool, str]]:
        """Each component's (ready, reason), plus the group's drain state."""
        status = {c.name: c.readiness() for c in self.items}
        if self.draining:
            status["service"] = (False, "draining")
        return status
