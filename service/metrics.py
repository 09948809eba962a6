"""Prometheus metrics with a per-app registry (several apps in one process do not clash).

* ``agloc_http_requests_total{endpoint, method, status}`` — requests answered;
* ``agloc_http_request_duration_seconds{endpoint, method}`` — end-to-end latency;
* ``agloc_stage_duration_seconds{endpoint, stage}`` — per-stage time of localisation
  (parse, preprocess, embed, search, rerank, estimate, total);
* ``agloc_pool_rejections_total`` — jobs refused with 503 because the pool was saturated;
* ``agloc_requests_in_progress{endpoint}``.

``endpoint`` is the route template (``/tiles/{tile_id}``), never the raw path, so label values
stay bounded; requests matching no route count as ``unmatched``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from service.uploads import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.15, 0.25, 0.4, 0.6, 1.0, 2.5, 5.0, 10.0, 30.0)

CONTENT_TYPE = CONTENT_TYPE_LATEST


class Metrics:
    """The app's metrics and their registry."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            "agloc_http_requests", "HTTP requests answered", ["endpoint", "method", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "agloc_http_request_duration_seconds", "HTTP request latency (s)", ["endpoint", "method"],
            buckets=LATENCY_BUCKETS, registry=self.registry,
        )
        self.stages = Histogram(
            "agloc_stage_duration_seconds", "localisation stage time (s)", ["endpoint", "stage"],
            buckets=LATENCY_BUCKETS, registry=self.registry,
        )
        self.rejections = Counter("agloc_pool_rejections", "jobs refused: pool saturated", registry=self.registry)
        self.in_progress = Gauge(
            "agloc_requests_in_progress", "requests being handled", ["endpoint"], registry=self.registry
        )

    def observe_stages(self, endpoint: str, timing_ms: Mapping[str, float]) -> None:
        """Record a result's ``timing_ms`` (milliseconds) under ``endpoint``."""
        for stage, ms in timing_ms.items():
            self.stages.labels(endpoint, stage).observe(float(ms) / 1000.0)

    def render(self) -> bytes:
        """The text exposition format."""
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Count and time every HTTP request by route template, method and status."""

    def __init__(self, app: ASGIApp, *, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def recording_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, recording_send)
        finally:
            route = scope.get("route")
            endpoint = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(endpoint, scope.get("method", ""), str(status)).inc()
            self.metrics.latency.labels(endpoint, scope.get("method", "")).observe(time.perf_counter() - t0)
