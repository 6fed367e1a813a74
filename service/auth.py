"""API keys and tenants at the door: with keys configured, every route but the probes and the page
needs ``Authorization: Bearer <key>``, and the key names the request's tenant.

Enforced by :class:`ApiKeyMiddleware` for the whole app (including /docs, /metrics, unknown paths and
any router added later), so a new router is protected without doing anything. The keys and their
formats are :mod:`service.tenants`; a key is compared in constant time and never logged. The tenant
goes into the ASGI scope (:func:`scope_tenant`), where the route dependency
(``service.deps.TenantDep``) and the access log read it. Without keys every request is the
``anonymous`` tenant. The OpenAPI document states the scheme (``service.app``).
"""

from __future__ import annotations

from collections.abc import Iterable

from starlette.types import ASGIApp, Receive, Scope, Send

from service.errors import error_response
from service.tenants import ANONYMOUS_TENANT, KeySource, Tenant

# Paths that never need a key: liveness and readiness probes.
PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})
TENANT_SCOPE_KEY = "worlddrive.tenant"


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, else None."""
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return None
    return token.strip()


def scope_tenant(scope: Scope) -> Tenant | None:
    """The tenant :class:`ApiKeyMiddleware` found for this request; None on a public path without keys
    checked, or before the middleware ran."""
    return scope.get(TENANT_SCOPE_KEY)


class ApiKeyMiddleware:
    """Names each request's tenant; answers 401 (JSON error format, ``WWW-Authenticate: Bearer``) to
    requests without a valid key when keys are configured."""

    def __init__(self, app: ASGIApp, keys: KeySource, public_paths: Iterable[str] = PUBLIC_PATHS) -> None:
        self.app = app
        self.keys = keys
        self.public_paths = frozenset(public_paths)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if not self.keys.enabled:
            scope[TENANT_SCOPE_KEY] = ANONYMOUS_TENANT
            await self.app(scope, receive, send)
            return
        if scope["path"] in self.public_paths:
            await self.app(scope, receive, send)
            return
        authorization = None
        for name, value in scope["headers"]:
            if name == b"authorization":
                authorization = value.decode("latin-1")
                break
        token = bearer_token(authorization)
        tenant = None if token is None else self.keys.ring().match(token)
        if tenant is None:
            reason = "missing Authorization: Bearer <key>" if token is None else "unknown API key"
            response = error_response(
                401, "unauthorized", reason, "Authorization", headers={"WWW-Authenticate": "Bearer"}
            )
            await response(scope, receive, send)
            return
        scope[TENANT_SCOPE_KEY] = tenant
        await self.app(scope, receive, send)
