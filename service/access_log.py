"""The access log and the per-tenant request counter: one line and one count per request, naming its
tenant.

``worlddrive.access`` logs ``GET /simulate/sim_x 404 1.2ms tenant=acme`` (the request ID comes with
the log format, ``service.request_ids``). The path is logged without its query; headers, and so the
key, never are. ``tenant_requests_total{tenant, route, status}`` counts the same requests, with
labels of bounded cardinality only: ``tenant`` is a configured tenant name (or ``anonymous``, or
``-`` for a request with none: a probe, the page, a 401), ``route`` the matched route's method and
path template (``GET /simulate/{job_id}``; ``other`` for anything unmatched, so a scanner's paths
cannot grow the series), ``status`` the status code.

The middleware sits outside the API-key check (so 401s are counted) and inside the request IDs. A
streamed answer (``/simulate/{id}/events``) is logged when its stream ends.
"""

from __future__ import annotations

import logging
import time

from prometheus_client import CollectorRegistry, Counter
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import scope_tenant

log = logging.getLogger("worlddrive.access")

NO_TENANT = "-"
OTHER_ROUTE = "other"


MAX_LOGGED_PATH = 300


def route_label(scope: Scope) -> str:
    """``METHOD /path/{template}`` of the route that served the request, else ``other`` (no route, or
    one that matched the path only: a 405)."""
    route = scope.get("route")
    path = getattr(route, "path", None)
    methods = getattr(route, "methods", None)
    if path is None or not methods or scope["method"] not in methods:
        return OTHER_ROUTE
    return f"{scope['method']} {path}"


def printable(text: str, limit: int = MAX_LOGGED_PATH) -> str:
    """``text`` fit for one log line: control characters as ``?`` (no forged lines), at most ``limit``."""
    cleaned = "".join(char if char.isprintable() else "?" for char in text[:limit])
    return cleaned + ("..." if len(text) > limit else "")


class AccessLogMiddleware:
    """Logs (when ``log_requests``) and counts every HTTP request once it is answered."""

    def __init__(self, app: ASGIApp, registry: CollectorRegistry, log_requests: bool = True) -> None:
        self.app = app
        self.log_requests = log_requests
        self.requests = Counter(
            "tenant_requests",
            "HTTP requests by tenant, route and status",
            ["tenant", "route", "status"],
            registry=registry,
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        began = time.perf_counter()
        status = 500  # what the client gets if the app raises before it answers

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            tenant = scope_tenant(scope)
            name = NO_TENANT if tenant is None else tenant.name
            self.requests.labels(name, route_label(scope), str(status)).inc()
            if self.log_requests:
                log.info(
                    "%s %s %d %.1fms tenant=%s",
                    printable(scope["method"], 16),
                    printable(scope["path"]),
                    status,
                    1000 * (time.perf_counter() - began),
                    name,
                )
