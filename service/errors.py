"""The service's one JSON error format, and the handlers that produce it for every error path.

Every non-2xx answer has the body
``{"error": {"code": str, "field": str | null, "reason": str, "request_id": str | null}}``:
``code`` is stable and machine-readable, ``field`` names the offending input (``frames[2]``,
``ego_status.velocity``, ``k``, the ``X-Deadline-Ms`` header ...) when there is one, ``reason`` is
for people, ``request_id`` is the request's ``X-Request-ID`` (see :mod:`service.request_ids`).
Raise :class:`ApiError` (or ``model.types.InvalidInputError``, which becomes a 422) from any route;
anything unexpected becomes a stable 500 without internals, logged with its traceback. The body's model is
:class:`service.schemas.errors.ErrorResponse`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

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


def error_response(
    status_code: int,
    code: str,
    reason: str,
    field: str | None = None,
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    body = {"error": {"code": code, "field": field, "reason": reason, "request_id": current_request_id()}}
    return JSONResponse(body, status_code=status_code, headers=dict(headers or {}))


def _location(loc: tuple[object, ...]) -> str:
    parts = [str(part) for part in loc if part not in ("body", "query", "header", "path")]
    return ".".join(parts) or "body"


def install_error_handlers(app: FastAPI) -> None:
    """Route every error path of ``app`` through the one JSON format."""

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
    async def _http(_: Request, error: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed", 413: "body_too_large"}.get(
            error.status_code, f"http_{error.status_code}"
        )
        return error_response(error.status_code, code, str(error.detail), None, error.headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, error: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "internal_error", "internal server error")
