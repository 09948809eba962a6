"""Optional API keys (``AGLOC_API_KEYS``): header ``X-API-Key: KEY`` or ``Authorization: Bearer KEY``.

Enforced by a pure ASGI middleware *before* the request body is read (an unauthenticated client
cannot make the server parse an upload); ``/healthz``, ``/readyz`` and the map page (``/`` and its files
under ``/static/``, which hold no data: the page asks for the key) are exempt. Keys are compared
with :func:`hmac.compare_digest` against every configured key (no early exit, no length shortcut).
The FastAPI security schemes in :mod:`service.routes` only document the two ways in OpenAPI.

Optional rate limit (``AGLOC_RATE_LIMIT_PER_MIN``, off by default): a token bucket per API key (per
client address when no keys are configured) refills at that many requests per minute and holds
``AGLOC_RATE_LIMIT_BURST`` tokens; a request finding it empty gets 429 with ``Retry-After`` (whole
seconds until a token is back), before its body is read. Health endpoints and the map page are exempt.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence

from service.uploads import ASGIApp, Receive, Scope, Send, send_json_lingering

EXEMPT_PATHS: frozenset[str] = frozenset({"/healthz", "/readyz", "/"})
EXEMPT_PREFIX = "/static/"
"""Paths under it (the map page's script, stylesheet and images) need no key either."""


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


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).digest()


def matching_key(presented: Sequence[str], keys: Sequence[str]) -> str | None:
    """The configured key a request presents, or None; every pair is compared, in constant time.

    Both sides are hashed to 32 bytes first, so neither the comparison time nor its early exit on a
    length mismatch tells anything about a configured key's length or content.
    """
    found: str | None = None
    for p in presented:
        dp = _digest(p)
        for k in keys:
            if hmac.compare_digest(dp, _digest(k)) and found is None:
                found = k
    return found


def key_allowed(presented: Sequence[str], keys: Sequence[str]) -> bool:
    """True when any presented key equals a configured key (constant-time comparisons)."""
    return matching_key(presented, keys) is not None


class RateLimiter:
    """Token buckets: ``per_min`` requests per minute per identity, ``burst`` at once.

    :meth:`acquire` returns 0.0 when the request may go, else the seconds until a token is back.
    At most ``max_identities`` buckets are kept (least recently used dropped: they were idle).
    """

    def __init__(
        self, per_min: float, burst: int, *, max_identities: int = 10_000, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if per_min <= 0 or burst < 1:
            raise ValueError(f"per_min must be > 0 and burst >= 1, got {per_min}, {burst}")
        self.rate = float(per_min) / 60.0
        self.burst = float(burst)
        self.max_identities = int(max_identities)
        self.clock = clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._lock = threading.Lock()

    def acquire(self, identity: str) -> float:
        """Take one token for ``identity``; 0.0 if granted, else seconds to wait (> 0)."""
        now = self.clock()
        with self._lock:
            tokens, last = self._buckets.pop(identity, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.rate)
            wait = 0.0
            if tokens >= 1.0:
                tokens -= 1.0
            else:
                wait = (1.0 - tokens) / self.rate
            self._buckets[identity] = (tokens, now)
            while len(self._buckets) > self.max_identities:
                self._buckets.popitem(last=False)
            return wait


def _client_identity(scope: Scope) -> str:
    client = scope.get("client")
    return f"addr:{client[0]}" if client else "addr:?"


class ApiKeyMiddleware:
    """401 for requests without a valid key when keys are configured; 429 when the key's (or, without
    keys, the client address's) rate limit is exhausted; health endpoints exempt from both."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        keys: Sequence[str],
        max_drain_bytes: int,
        linger_s: float,
        rate_limiter: RateLimiter | None = None,
    ) -> None:
        self.app = app
        self.keys = [k for k in keys if k]
        self.max_drain_bytes = max_drain_bytes
        self.linger_s = linger_s
        self.rate_limiter = rate_limiter

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, status: int, detail: str,
                      headers: dict[str, str]) -> None:
        await send_json_lingering(
            send, receive, status, detail, headers=headers, max_bytes=self.max_drain_bytes,
            linger_s=self.linger_s, scope=scope,
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path") or ""
        if scope["type"] != "http" or path in EXEMPT_PATHS or path.startswith(EXEMPT_PREFIX):
            await self.app(scope, receive, send)
            return
        identity = None
        if self.keys:
            key = matching_key(presented_keys(scope.get("headers", [])), self.keys)
            if key is None:
                await self._refuse(
                    scope, receive, send, 401,
                    "missing or invalid API key (send X-API-Key: KEY or Authorization: Bearer KEY)",
                    {"WWW-Authenticate": "Bearer"},
                )
                return
            identity = "key:" + hashlib.sha256(key.encode()).hexdigest()[:16]
        if self.rate_limiter is not None:
            wait = self.rate_limiter.acquire(identity or _client_identity(scope))
            if wait > 0:
                retry = max(1, math.ceil(wait))
                await self._refuse(
                    scope, receive, send, 429,
                    f"rate limit exceeded ({self.rate_limiter.rate * 60:g} requests per minute, "
                    f"AGLOC_RATE_LIMIT_PER_MIN); retry after {retry} s",
                    {"Retry-After": str(retry)},
                )
                return
        await self.app(scope, receive, send)
