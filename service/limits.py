"""Request body size limit, answered in the service's JSON error format (413).

A declared ``Content-Length`` over the limit is refused before the body is read; a chunked body is
counted as it streams and refused as soon as it passes the limit.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import ApiError, error_response


def too_large(limit: int) -> ApiError:
    return ApiError(413, "body_too_large", f"request body over {limit} bytes", "body")


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope["headers"]:
            if name == b"content-length":
                if not value.isdigit() or int(value) > self.max_body_bytes:
                    error = too_large(self.max_body_bytes)
                    response = error_response(error.status_code, error.code, error.reason, error.field)
                    await response(scope, receive, send)
                    return
                break
        received = 0

        async def counted_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise too_large(self.max_body_bytes)  # inside the route: the error handler answers
            return message

        await self.app(scope, counted_receive, send)
