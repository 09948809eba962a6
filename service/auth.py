"""Optional API keys (``AGLOC_API_KEYS``): header ``X-API-Key: KEY`` or ``Authorization: Bearer KEY``.

Enforced by a pure ASGI middleware *before* the request body is read (an unauthenticated client
cannot make the server parse an upload); ``/healthz`` and ``/readyz`` are exempt. Keys are compared
with :func:`hmac.compare_digest`. The FastAPI security schemes in :mod:`service.routes` only document
the two ways in OpenAPI.
"""

from __future__ import annotations

import hmac
from collections.abc import Iterable, Sequence

from service.uploads import ASGIApp, Receive, Scope, Send, send_json_lingering

EXEMPT_PATHS: frozenset[str] = frozenset({"/healthz", "/readyz"})


def presented_keys(headers: Iterable[tuple[bytes, bytes]]) -> list[str]:
    """Keys a request presents (``X-API-Key`` and ``Authorization: Bearer``)."""
    found: list[str] = []
    for key, value in headers:
        if key == b"x-api-key":
            found.append(value.decode("latin-1").strip())
        elif key == b"authorization":
            scheme, _, token = value.decode("latin-1").partition(" ")
            if scheme.lower() == "bearer":
                found.append(token.strip())
    return found


def key_allowed(presented: Sequence[str], keys: Sequence[str]) -> bool:
    """True when any presented key equals a configured key (constant-time comparisons)."""
    ok = False
    for p in presented:
        for k in keys:
            ok |= hmac.compare_digest(p.encode(), k.encode())
    return ok


class ApiKeyMiddleware:
    """401 for requests without a valid key when keys are configured; health endpoints exempt."""

    def __init__(self, app: ASGIApp, *, keys: Sequence[str], max_drain_bytes: int, linger_s: float) -> None:
        self.app = app
        self.keys = [k for k in keys if k]
        self.max_drain_bytes = max_drain_bytes
        self.linger_s = linger_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] != "http"
            or not self.keys
            or scope.get("path") in EXEMPT_PATHS
            or key_allowed(presented_keys(scope.get("headers", [])), self.keys)
        ):
            await self.app(scope, receive, send)
            return
        await send_json_lingering(
            send, receive, 401, "missing or invalid API key (send X-API-Key: KEY or Authorization: Bearer KEY)",
            headers={"WWW-Authenticate": "Bearer"}, max_bytes=self.max_drain_bytes, linger_s=self.linger_s, scope=scope,
        )
