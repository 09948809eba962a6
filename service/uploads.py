"""Upload size limit on the bytes actually received (pure ASGI middleware).

A ``Content-Length`` above the limit is refused before any byte is read; otherwise the request body
is counted as it streams in (so ``Transfer-Encoding: chunked`` without a length cannot bypass the
limit) and the request fails with 413 as soon as the count crosses the limit. The rest of the body
is then read and discarded for at most ``linger_s`` seconds / ``max_bytes`` more bytes before the
response completes — like nginx's lingering close — so a client still sending can read the 413
instead of seeing a reset connection. Nothing beyond the limit is kept.

Uploads are decoded by :func:`parse_upload` in sandbox processes (:mod:`indexer.sandbox`: memory cap
``AGLOC_PARSE_MEMORY_MB``, time budget ``AGLOC_PARSE_TIMEOUT_S``), started and stopped with the app.
"""

from __future__ import annotations

import asyncio
import functools
import json
import threading
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import TYPE_CHECKING, Any

from starlette.exceptions import HTTPException

from indexer.sandbox import SandboxLimit, SandboxPool

if TYPE_CHECKING:
    from indexer.io import PointCloud

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


class UploadTooLarge(HTTPException):
    """The request body crossed the upload limit (413). An HTTPException so FastAPI passes it through."""

    def __init__(self, limit_bytes: int) -> None:
        super().__init__(413, f"upload larger than the limit of {limit_bytes / 1e6:g} MB (AGLOC_MAX_UPLOAD_MB)")


async def drain_body(receive: Receive, *, max_bytes: int, linger_s: float) -> None:
    """Read and discard the rest of a request body: at most ``max_bytes`` bytes or ``linger_s`` seconds."""
    deadline = time.monotonic() + linger_s
    seen = 0
    while seen <= max_bytes:
        left = deadline - time.monotonic()
        if left <= 0:
            return
        try:
            message = await asyncio.wait_for(receive(), timeout=left)
        except asyncio.TimeoutError:
            return
        if message["type"] != "http.request":
            return
        seen += len(message.get("body", b""))
        if not message.get("more_body", False):
            return


async def send_json_lingering(
    send: Send,
    receive: Receive,
    status: int,
    detail: str,
    *,
    headers: dict[str, str] | None = None,
    max_bytes: int,
    linger_s: float,
    scope: Scope | None = None,
) -> None:
    """Answer ``{"detail": ...}`` without reading the request, then drain its body (bounded) and close.

    A client that sent ``Expect: 100-continue`` has not sent its body yet and will not after a final
    answer, so nothing is drained (reading would make the server emit a 100 after the final response).
    """
    body = json.dumps({"detail": detail}).encode()
    raw = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    if scope is not None and _header(scope, b"expect") == b"100-continue":
        await send({"type": "http.response.body", "body": body, "more_body": False})
        return
    await send({"type": "http.response.body", "body": body, "more_body": True})
    await drain_body(receive, max_bytes=max_bytes, linger_s=linger_s)
    await send({"type": "http.response.body", "body": b"", "more_body": False})


def _header(scope: Scope, name: bytes) -> bytes | None:
    for key, value in scope.get("headers", []):
        if key == name:
            return value.lower()
    return None


def _content_length(scope: Scope) -> int | None:
    value = _header(scope, b"content-length")
    try:
        return None if value is None else int(value)
    except ValueError:
        return None


class BodySizeLimitMiddleware:
    """Refuse request bodies larger than ``max_bytes`` with 413, counting the bytes received."""

    def __init__(self, app: ASGIApp, *, max_bytes: int, linger_s: float = 5.0) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)
        self.linger_s = float(linger_s)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await send_json_lingering(
                send, receive, 413, UploadTooLarge(self.max_bytes).detail,
                max_bytes=self.max_bytes, linger_s=self.linger_s, scope=scope,
            )
            return
        received = 0
        exceeded = False

        async def counting_receive() -> Message:
            nonlocal received, exceeded
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    exceeded = True
                    raise UploadTooLarge(self.max_bytes)
            return message

        async def lingering_send(message: Message) -> None:
            if exceeded and message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), (b"connection", b"close")]}
            if exceeded and message["type"] == "http.response.body" and not message.get("more_body", False):
                await send({**message, "more_body": True})
                await drain_body(receive, max_bytes=self.max_bytes, linger_s=self.linger_s)
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                return
            await send(message)

        await self.app(scope, counting_receive, lingering_send)


# ----------------------------------------------------------------------------------------------------
# decoding uploads in the sandbox (indexer.sandbox): one active pool per process


_PARSE_SETTING = {"memory": "AGLOC_PARSE_MEMORY_MB", "timeout": "AGLOC_PARSE_TIMEOUT_S", "crash": ""}
_active_pools: list[SandboxPool] = []
_active_lock = threading.Lock()


def start_parse_sandbox(*, size: int, memory_mb: int, timeout_s: float) -> SandboxPool:
    """Start ``size`` decoding processes and make them the ones :func:`parse_upload` uses.

    One service per process is the deployed case; when several apps run in one process (tests), the
    most recently started pool that is still open serves every app.
    """
    pool = SandboxPool(size, memory_mb=memory_mb, timeout_s=timeout_s)
    with _active_lock:
        _active_pools.append(pool)
    return pool


def stop_parse_sandbox(pool: SandboxPool) -> None:
    """Stop ``pool``'s processes; :func:`parse_upload` falls back to the previous pool, if any."""
    with _active_lock:
        if pool in _active_pools:
            _active_pools.remove(pool)
    pool.close()


def _active_pool() -> SandboxPool | None:
    with _active_lock:
        return _active_pools[-1] if _active_pools else None


def _child_parser(name: str) -> Callable[[bytes], PointCloud]:
    """What a sandbox child runs on the upload's bytes (picklable: a module-level function + name)."""
    from indexer.io import read_point_cloud

    return functools.partial(read_point_cloud, name=name)


def parse_upload(data: bytes, name: str) -> PointCloud:
    """Decode an upload (bytes) to a PointCloud in the active sandbox, else in this process.

    Raises InvalidPointCloud (from the decoder) or SandboxLimit whose message names the upload and
    the setting whose limit was hit.
    """
    from indexer.io import read_point_cloud

    pool = _active_pool()
    if pool is None:
        return read_point_cloud(data, name=name)
    try:
        return pool.run(_child_parser(name), data)
    except SandboxLimit as exc:
        setting = _PARSE_SETTING[exc.kind]
        raise SandboxLimit(exc.kind, f"{name}: {exc}" + (f" ({setting})" if setting else "")) from None
