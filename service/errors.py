"""The service's one JSON error format, and the handlers that produce it for every error path.

Every non-2xx answer has the body
``{"error": {"code": str, "field": str | null, "reason": str, "request_id": str | null}}``:
``code`` is stable and machine-readable, ``field`` names the offending input (``frames[2]``,
``ego_status.velocity``, ``k``, the ``X-Deadline-Ms`` header ...) when there is one, ``reason`` is
for people, ``request_id`` is the request's ``X-Request-ID`` (see :mod:`service.request_ids`).
Raise :class:`ApiError` (or ``model.types.InvalidInputError``, which becomes a 422) from any route;
anything unexpected becomes a stable 500 without internals, logged with its traceback. A 405 lists
in ``Allow`` every method of the path, from all of its routes. The body's model is
:class:`service.schemas.errors.ErrorResponse`.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Mapping

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.types import InvalidInputError
from service.request_ids import current_request_id

log = logging.getLogger(__name__)


class ApiError(Exception):
    """An error answered on purpose, with its status code."""

    def __init__(
        self,
        status_code: int,
        code: str,
        reason: str,
        field: str | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(f"{status_code} {code}: {reason}")
        self.status_code = status_code
        self.code = code
        self.reason = reason
        self.field = field
        self.headers = dict(headers or {})


def invalid_input(field: str, reason: str) -> ApiError:
    """A 422 naming the field."""
    return ApiError(422, "invalid_input", reason, field=field)


def client_closed() -> ApiError:
    """A 499: the client disconnected before its request was served (nobody reads the answer)."""
    return ApiError(499, "client_closed", "the client disconnected before its request was served")


def error_response(
    status_code: int,
    code: str,
    reason: str,
    field: str | None = None,
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    body = {"error": {"code": code, "field": field, "reason": reason, "request_id": current_request_id()}}
    return JSONResponse(body, status_code=status_code, headers=dict(headers or {}))


PARAMETER_LOCATIONS = ("query", "header", "path", "cookie")


def _location(loc: tuple[object, ...]) -> str:
    """The field a FastAPI validation error names: a parameter by its name (pydantic may add the
    union member it tried, ``constrained-str``), a body field by its path (``ego_status.velocity``)."""
    if len(loc) >= 2 and loc[0] in PARAMETER_LOCATIONS:
        return str(loc[1])
    parts = [str(part) for part in loc if part != "body"]
    return ".".join(parts) or "body"


class MethodTable:
    """The methods each path answers, gathered from every route, for the ``Allow`` of a 405.

    Starlette's 405 names only the methods of the first route that matched the path, so
    ``OPTIONS /simulate`` said ``Allow: POST`` although ``GET /simulate`` exists."""

    def __init__(self, routes: Iterable[object]) -> None:
        self._routes: list[tuple[re.Pattern[str], frozenset[str]]] = [
            (route.path_regex, frozenset(route.methods))  # type: ignore[attr-defined]
            for route in routes
            if getattr(route, "methods", None) and getattr(route, "path_regex", None)
        ]

    def allowed(self, path: str) -> list[str]:
        return sorted({method for regex, methods in self._routes if regex.match(path) for method in methods})


def install_error_handlers(app: FastAPI, methods: MethodTable) -> None:
    """Route every error path of ``app`` through the one JSON format; ``methods``: its routes'."""

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, error: ApiError) -> JSONResponse:
        return error_response(error.status_code, error.code, error.reason, error.field, error.headers)

    @app.exception_handler(InvalidInputError)
    async def _invalid_input(_: Request, error: InvalidInputError) -> JSONResponse:
        return error_response(422, "invalid_input", error.reason, error.field)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, error: RequestValidationError) -> JSONResponse:
        first = error.errors()[0] if error.errors() else {"loc": (), "msg": "invalid request"}
        return error_response(
            422, "invalid_input", str(first.get("msg")), _location(tuple(first.get("loc", ())))
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, error: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed", 413: "body_too_large"}.get(
            error.status_code, f"http_{error.status_code}"
        )
        headers = dict(error.headers or {})
        if error.status_code == 405:
            headers["Allow"] = ", ".join(methods.allowed(request.url.path))
        return error_response(error.status_code, code, str(error.detail), None, headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, error: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "internal_error", "internal server error")
