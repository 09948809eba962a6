"""The one place where exceptions become HTTP answers; every error body is ``{"detail": "..."}``.

| exception | status |
|---|---|
| :class:`model.errors.UnsupportedFormat` (not PLY/PCD/LAS/LAZ by its bytes) | 415 |
| :class:`model.errors.InvalidPointCloud` (corrupt, empty, NaN, too sparse, ...) | 422 |
| :class:`indexer.localizer.LocalizeParameterError`, request validation | 422 |
| :class:`indexer.sandbox.SandboxLimit` ``kind == "memory"`` (decoding hit AGLOC_PARSE_MEMORY_MB) | 413 |
| :class:`indexer.sandbox.SandboxLimit` ``"timeout"`` / ``"crash"`` (AGLOC_PARSE_TIMEOUT_S, decoder died) | 422 |
| :class:`service.pool.Saturated` | 503 + ``Retry-After`` |
| :class:`NotReady` (store or model not loaded) | 503 |
| :class:`MapTileError` (map tile outside the 2^z grid, store without rasters) | 404 |
| HTTPException (404, 413, 401, ...) | its own |
| anything else | 500 ``internal error`` (logged with its traceback) |
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from indexer.localizer import LocalizeParameterError
from indexer.sandbox import SandboxLimit
from model.errors import InvalidPointCloud, UnsupportedFormat
from service.pool import Saturated

log = logging.getLogger("agloc.service")


class NotReady(Exception):
    """The store or the model is not loaded; the message gives the reason."""


class UnsupportedMediaType(Exception):
    """The request body is not multipart/form-data."""


class MapTileError(Exception):
    """A map tile that does not exist: x or y outside zoom z's 2^z grid, or a store without rasters."""


def error_response(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    """``{"detail": detail}`` with ``status``."""
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


def _format_validation(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body",)) or "request"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


_MESSAGE_STATUS: dict[type[Exception], int] = {
    UnsupportedFormat: 415,
    UnsupportedMediaType: 415,
    InvalidPointCloud: 422,  # UnsupportedFormat is a subclass; the most specific handler wins
    LocalizeParameterError: 422,
    MapTileError: 404,
}
"""Exceptions answered with their own message as the detail."""

SANDBOX_LIMIT_STATUS: dict[str, int] = {"memory": 413, "timeout": 422, "crash": 422}
"""Status of a :class:`SandboxLimit` by its ``kind`` (the message says which limit was hit)."""


def _message_handler(status: int):  # noqa: ANN202
    async def handler(_: Request, exc: Exception) -> JSONResponse:
        return error_response(status, str(exc))

    return handler


def install_error_handlers(app: FastAPI) -> None:
    """Register the exception → status mapping on ``app``."""

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_response(exc.status_code, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, _format_validation(exc))

    for exc_type, status in _MESSAGE_STATUS.items():
        app.add_exception_handler(exc_type, _message_handler(status))

    @app.exception_handler(SandboxLimit)
    async def _sandbox_limit(_: Request, exc: SandboxLimit) -> JSONResponse:
        return error_response(SANDBOX_LIMIT_STATUS[exc.kind], str(exc))

    @app.exception_handler(Saturated)
    async def _saturated(request: Request, exc: Saturated) -> JSONResponse:
        metrics = getattr(request.app.state, "metrics", None)
        if metrics is not None:
            metrics.rejections.inc()
        return error_response(503, str(exc), {"Retry-After": str(exc.retry_after_s)})

    @app.exception_handler(NotReady)
    async def _not_ready(_: Request, exc: NotReady) -> JSONResponse:
        return error_response(503, f"not ready: {exc}")

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error", exc_info=exc)
        return error_response(500, "internal error")
