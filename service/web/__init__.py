"""The browser page at ``/``: pick a benchmark scene or upload frames, see plans, watch simulated futures."""

from service.web.routes import PUBLIC_PATHS, router

__all__ = ["PUBLIC_PATHS", "router"]
