"""The body of every error answer, and the OpenAPI ``responses`` entries that document it."""

from __future__ import annotations

from pydantic import BaseModel


class ErrorDetail(BaseModel):
    code: str
    field: str | None = None
    reason: str
    request_id: str | None = None


class ErrorResponse(BaseModel):
    """Body of every 4xx/5xx answer."""

    error: ErrorDetail


# Documented on routes: ``responses=error_responses(413, 422, 503)``.
DESCRIPTIONS = {
    400: "malformed request",
    401: "missing or wrong API key",
    404: "no such resource",
    405: "method not allowed; `Allow` lists the path's methods",
    409: "conflict with the resource's state",
    410: "gone: deleted after the retention period",
    413: "request body over the configured limit",
    415: "unsupported content type",
    416: "the Range header is outside the file",
    422: "invalid input; `field` names it",
    429: "over a per-tenant limit (request rate or queued jobs); see Retry-After",
    499: "the client disconnected before its request was served",
    503: "overloaded, a deadline that cannot be met, draining or not ready; see Retry-After",
}


def error_responses(*status_codes: int) -> dict[int | str, dict[str, object]]:
    """OpenAPI ``responses`` entries for the given error statuses, each with the error body."""
    return {
        code: {"model": ErrorResponse, "description": DESCRIPTIONS.get(code, "error")}
        for code in status_codes
    }
