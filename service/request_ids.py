"""Request IDs: every answer carries an ``X-Request-ID``, and so does every log line of its request.

A client's own ID (1-128 characters of letters, digits and ``._:-``; e.g. a UUID, nginx's
``$request_id`` or a trace id) is kept, anything else is replaced by a fresh UUID (hex), so log
lines stay one line and greppable. The ID travels in a context variable (``asgi-correlation-id``),
is echoed in the response header and in every error body, and is added to log records by
:class:`RequestIdFilter` (``-`` outside a request). The micro-batcher's threads log the IDs of the
requests in a failed batch.
"""

from __future__ import annotations

import logging
import re

from asgi_correlation_id import CorrelationIdMiddleware, correlation_id
from fastapi import FastAPI

HEADER = "X-Request-ID"
_ACCEPTED = re.compile(r"[A-Za-z0-9._:-]{1,128}")


def valid_request_id(value: str) -> bool:
    """Whether a client-sent ID is kept (else a new one is generated)."""
    return _ACCEPTED.fullmatch(value) is not None


def current_request_id() -> str | None:
    """The ID of the request being handled on this task or thread, if any."""
    return correlation_id.get()


def add_request_ids(app: FastAPI) -> None:
    """Install the middleware on ``app``; call it last, so it is outermost (401s and 413s carry IDs)."""
    app.add_middleware(CorrelationIdMiddleware, header_name=HEADER, validator=valid_request_id)


class RequestIdFilter(logging.Filter):
    """Sets ``record.request_id`` for format strings such as ``[%(request_id)s]``."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = current_request_id() or "-"
        return True
