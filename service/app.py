"""The FastAPI application: :func:`create_app` builds one from :class:`service.settings.ServiceSettings`.

At start-up the lifespan loads the store — or a catalog of shard stores (:mod:`indexer.catalog`, served as
one store) — and then the model its manifest names (or ``settings.model``), and refuses weights, or a store
file, whose sha256 differs from the manifest's. Until both are loaded,
or when loading failed, every endpoint but ``/healthz`` answers 503 with the reason (``/readyz``
included) — the service never half-serves. Tests and the CLI can pass ready :class:`Resources`
(dependency injection).

Middleware, outermost first: metrics (counts every answer) → CORS (only when AGLOC_CORS_ORIGINS is
set) → API keys and rate limit (before any body byte is read) → upload size limit (on the bytes
received) → routes. The lifespan also starts the upload-decoding sandbox processes
(:func:`service.uploads.start_parse_sandbox`, unless ``parse_sandbox`` is off) and stops them.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import FastAPI

from indexer.localizer import Localizer
from service.auth import ApiKeyMiddleware, RateLimiter
from service.errors import install_error_handlers
from service.maps import router as map_router
from service.metrics import Metrics, MetricsMiddleware
from service.pool import WorkPool
from service.routes import router
from service.settings import ServiceSettings
from service.uploads import BodySizeLimitMiddleware, start_parse_sandbox, stop_parse_sandbox

log = logging.getLogger("agloc.service")

DESCRIPTION = """Aerial–ground LiDAR localisation: upload a ground LiDAR scan, get the matching ALS tiles
and a position estimate.

**Scan convention.** A scan is given in the sensor's local frame: metres, z up, origin at the sensor;
no CRS is needed. Formats: PLY (ASCII or binary), PCD, LAS/LAZ.

**Errors** are `{"detail": "..."}` with the status code: 401 (API key), 413 (upload too large, or it
needs more memory to decode than `AGLOC_PARSE_MEMORY_MB`), 415 (not a point-cloud format), 422 (bad
parameters or an unusable scan, incl. one whose decoding overran `AGLOC_PARSE_TIMEOUT_S` or crashed
the decoder), 429 (rate limit, only when `AGLOC_RATE_LIMIT_PER_MIN` is set: retry after `Retry-After`
seconds), 503 (not ready, or busy: retry after `Retry-After` seconds).
"""


class ResourceError(Exception):
    """The store or the model could not be loaded; the message says why."""


@dataclass
class Resources:
    """What the service serves: the opened store (an :class:`indexer.store.Store` or an
    :class:`indexer.catalog.Catalog`), the embedder and the localizer over both."""

    store: Any
    embedder: Any
    localizer: Localizer

    def close(self) -> None:
        """Release the store."""
        close = getattr(self.store, "close", None)
        if callable(close):
            close()


def _load_embedder(model_ref: str, config: dict[str, Any], from_manifest: bool) -> Any:
    """The network by name/path (:meth:`model.embed.Embedder.load`), or — for a store indexed with the
    weight-free hand-crafted descriptor (manifest ``model.config.kind == "handcrafted"``) — that one,
    rebuilt from the manifest's parameters (its hash is still checked against the manifest)."""
    if from_manifest and config.get("kind") == "handcrafted":
        from model.handcrafted import HandcraftedEmbedder

        params = {k: int(config[k]) for k in ("rings", "sectors", "n_freq") if k in config}
        return HandcraftedEmbedder(**params)
    from model.embed import Embedder

    return Embedder.load(model_ref)


def load_resources(settings: ServiceSettings) -> Resources:
    """Open ``settings.store`` (a store or a catalog) and load its model; raise :class:`ResourceError` with a
    reason."""
    from indexer.catalog import open_store_or_catalog, reference_manifest
    from indexer.store import StoreError

    if settings.store is None:
        raise ResourceError("no store configured (agloc serve STORE or AGLOC_STORE)")
    try:
        path = local_store(settings)
        manifest = reference_manifest(path)
        model_info = manifest.get("model") or {}
        # the model the manifest names: what `agloc index --model` was given (a shipped name or a
        # weights path), else the model's own name
        model_ref = settings.model or str(model_info.get("source") or model_info.get("name"))
    except StoreError as exc:
        raise ResourceError(str(exc)) from exc
    try:
        embedder = _load_embedder(model_ref, (manifest.get("model") or {}).get("config") or {}, settings.model is None)
    except Exception as exc:  # any failure to load weights is a reason for /readyz, not a crash
        raise ResourceError(f"cannot load model {model_ref!r}: {exc}") from exc
    try:
        store = open_store_or_catalog(path, expected_model_hash=str(embedder.model_hash))
    except StoreError as exc:
        raise ResourceError(str(exc)) from exc
    try:
        for shard in getattr(store, "stores", [store]):
            _check_checksums(shard.path, shard.manifest)
    except ResourceError:
        store.close()
        raise
    return Resources(store, embedder, Localizer(store, embedder, shortlist=settings.shortlist,
                                                visibility_coverage=settings.visibility_coverage))


def local_store(settings: ServiceSettings) -> Path:
    """The store or catalog directory to open: ``settings.store``, or for a URL its local copy below
    ``settings.cache_dir``, brought up to date first (:func:`indexer.remote.pull`: only what changed is
    downloaded; every file checked against its sha256)."""
    from indexer.remote import cache_path, default_cache_dir, is_url, pull

    ref = settings.store
    if not is_url(str(ref)):
        return Path(str(ref))
    return pull(str(ref), cache_path(str(ref), settings.cache_dir or default_cache_dir() / "stores"))


def _check_checksums(root: Path, manifest: dict[str, Any]) -> None:
    """Every store file's sha256 against the manifest (``Store.open`` checks sizes only); a
    :class:`ResourceError` naming the first file that differs (a flipped bit, a replaced file)."""
    from model.files import sha256_file

    for rel, ent in sorted((manifest.get("files") or {}).items()):
        if sha256_file(root / rel) != ent.get("sha256"):
            raise ResourceError(f"{root}: {rel}: sha256 differs from the manifest (a corrupt store file; "
                                "see agloc verify)")


def _start_sandbox(settings: ServiceSettings) -> Any:
    """The upload-decoding processes (None when ``parse_sandbox`` is off)."""
    if not settings.parse_sandbox:
        return None
    return start_parse_sandbox(
        size=settings.parse_workers or settings.workers,
        memory_mb=settings.parse_memory_mb,
        timeout_s=settings.parse_timeout_s,
    )


def create_app(
    settings: ServiceSettings | None = None,
    *,
    resources: Resources | None = None,
    loader: Callable[[ServiceSettings], Resources] = load_resources,
) -> FastAPI:
    """Build the app. ``resources``: already loaded (CLI, tests); else ``loader(settings)`` at start-up."""
    settings = settings or ServiceSettings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.pool = WorkPool(settings.workers, settings.queue, retry_after_s=settings.retry_after_s)
        app.state.parse_sandbox = await asyncio.to_thread(_start_sandbox, settings)
        owned = resources is None
        if resources is not None:
            app.state.resources = resources
        else:
            try:
                app.state.resources = await asyncio.to_thread(loader, settings)
            except Exception as exc:
                app.state.not_ready = str(exc)
                log.error("agloc service not ready: %s", exc)
        try:
            yield
        finally:
            app.state.pool.shutdown()
            if app.state.parse_sandbox is not None:
                stop_parse_sandbox(app.state.parse_sandbox)
            if owned and app.state.resources is not None:
                app.state.resources.close()

    from importlib.metadata import PackageNotFoundError, version

    try:
        app_version = version("agloc")
    except PackageNotFoundError:  # pragma: no cover
        app_version = "0"
    app = FastAPI(title="agloc", version=app_version, description=DESCRIPTION, lifespan=lifespan)
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.resources = None
    app.state.pool = None
    app.state.parse_sandbox = None
    app.state.not_ready = "starting: store and model not loaded yet"
    install_error_handlers(app)
    app.include_router(router)
    app.include_router(map_router)
    app.add_middleware(BodySizeLimitMiddleware, max_bytes=settings.max_upload_bytes, linger_s=settings.linger_s)
    limiter = (
        RateLimiter(settings.rate_limit_per_min, settings.rate_limit_burst) if settings.rate_limit_per_min > 0 else None
    )
    app.add_middleware(
        ApiKeyMiddleware, keys=settings.api_keys, max_drain_bytes=settings.max_upload_bytes, linger_s=settings.linger_s,
        rate_limiter=limiter,
    )
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(
            CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
            allow_headers=["X-API-Key", "Authorization", "Content-Type"], expose_headers=["Retry-After"],
        )
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    return app
