"""Response models of the probes."""

from __future__ import annotations

from pydantic import BaseModel, Field


class ComponentReadiness(BaseModel):
    ready: bool
    reason: str = Field(description="`ok`, or what is missing (`model not loaded`, `draining`, ...)")


class ReadinessResponse(BaseModel):
    """``/readyz``'s body, 200 when ready and 503 when not."""

    ready: bool
    components: dict[str, ComponentReadiness] = Field(
        description="each lifespan component (plan, simulation) and, while draining, the service"
    )
