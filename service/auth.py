"""Optional API keys: with ``WORLDDRIVE_API_KEYS`` set, every route but the probes needs
``Authorization: Bearer <key>``.

Enforced by :class:`ApiKeyMiddleware` for the whole app (including /docs, /metrics, unknown paths and
any router added later), so a new router is protected without doing anything. Keys are compared in
constant time and never logged. The OpenAPI document states the scheme (``service.app``).
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterable

from pydantic import SecretStr
from starlette.types import ASGIApp, Receive, Scope, Send

from service.errors import error_response

# Paths that never need a key: liveness and readiness probes.
PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})


def key_matches(presented: str, keys: Iterable[SecretStr]) -> bool:
    """True when ``presented`` equals one of ``keys``. Every key is compared, as SHA-256 digests of
    equal length, in constant time, so neither a key's content nor its length leaks through timing."""
    candidate = hashlib.sha256(presented.encode()).digest()
    matched = False
    for key in keys:
        matched |= hmac.compare_digest(candidate, hashlib.sha256(key.get_secret_value().encode()).digest())
    return matched


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, else None."""
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return None
    return token.strip()


class ApiKeyMiddleware:
    """Answers 401 (JSON error format, ``WWW-Authenticate: Bearer``) to requests without a valid key."""

    def __init__(
        self, app: ASGIApp, keys: Iterable[SecretStr], public_paths: Iterable[str] = PUBLIC_PATHS
    ) -> None:
        self.app = app
        self.keys = tuple(keys)
        self.public_paths = frozenset(public_paths)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.keys or scope["path"] in self.public_paths:
            await self.app(scope, receive, send)
            return
        authorization = None
        for name, value in scope["headers"]:
            if name == b"authorization":
                authorization = value.decode("latin-1")
                break
        token = bearer_token(authorization)
        if token is None or not key_matches(token, self.keys):
            reason = "missing Authorization: Bearer <key>" if token is None else "unknown API key"
            response = error_response(
                401, "unauthorized", reason, "Authorization", headers={"WWW-Authenticate": "Bearer"}
            )
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)
