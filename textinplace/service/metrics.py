"""Prometheus metrics of one service (its own registry): requests, latency per route and per stage,
stream frames read and not, map size, the pools' load and what they turned away."""

from __future__ import annotations

import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.types import ASGIApp, Message, Receive, Scope, Send

BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "textinplace_requests", "HTTP requests by route and status", ["route", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "textinplace_request_seconds",
            "request latency by route",
            ["route"],
            buckets=BUCKETS,
            registry=self.registry,
        )
        self.stages = Histogram(
            "textinplace_stage_seconds",
            "seconds per pipeline stage (extraction, sts, retrieval, rerank, ...)",
            ["stage"],
            buckets=BUCKETS,
            registry=self.registry,
        )
        self.rejected = Counter(
            "textinplace_rejected", "requests answered 503 because a pool was full", ["pool"], registry=self.registry
        )
        self.stream_frames = Counter(
            "textinplace_stream_frames",
            "stream frames by whether the read policy read their text (yes) or answered from the VPR branch (no)",
            ["read"],
            registry=self.registry,
        )
        self.map_images = Gauge("textinplace_map_images", "images in the map", registry=self.registry)
        self.pending = Gauge(
            "textinplace_pool_pending", "calls running or waiting per pool", ["pool"], registry=self.registry
        )

    def observe_stages(self, seconds: dict[str, float]) -> None:
        for stage, value in seconds.items():
            self.stages.labels(stage).observe(value)

    def watch(self, map_images: Callable[[], int], pools: dict[str, Callable[[], int]]) -> None:
        self.map_images.set_function(map_images)
        for name, pending in pools.items():
            self.pending.labels(name).set_function(pending)


class RequestMetrics:
    """ASGI middleware counting each request by its route template (``other`` for unknown paths) and status."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def record_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, record_status)
        finally:
            route = getattr(scope.get("route"), "path", "other")
            self.metrics.requests.labels(route, str(status)).inc()
            self.metrics.latency.labels(route).observe(time.perf_counter() - start)
