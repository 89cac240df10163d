"""Prometheus metrics of one service instance (its own registry, so several apps can share a process)."""

from __future__ import annotations

import time

from fastapi import FastAPI, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector, generate_latest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.common.errors import error_response, log

# Inference on 2 CPU cores takes milliseconds to seconds; a GPU goes below a millisecond.
_SECONDS_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class ServiceMetrics:
    """Request counters (by route template, so /tracks/{track_id} is one series) and batcher figures."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("flowdance_requests", "HTTP requests answered.", ["endpoint", "method", "status"], registry=r)
        self.failures = Counter("flowdance_request_failures", "HTTP requests answered with a 4xx or 5xx status.", ["endpoint", "status"], registry=r)
        self.request_seconds = Histogram("flowdance_request_duration_seconds", "Time to answer an HTTP request.", ["endpoint"], buckets=_SECONDS_BUCKETS, registry=r)
        self.items = Counter("flowdance_items", "Items (rows) run through a model.", ["model"], registry=r)
        self.batches = Counter("flowdance_batch_executions", "Batched model executions.", ["model"], registry=r)
        self.batch_size = Histogram("flowdance_batch_size", "Items per batched execution.", ["model"], buckets=_BATCH_BUCKETS, registry=r)
        self.queue_seconds = Histogram("flowdance_queue_duration_seconds", "Time a job waited in the batcher's queue.", ["model"], buckets=_SECONDS_BUCKETS, registry=r)
        self.compute_seconds = Histogram("flowdance_compute_duration_seconds", "Time of one batched execution.", ["model"], buckets=_SECONDS_BUCKETS, registry=r)
        self.pending = Gauge("flowdance_pending_items", "Items waiting in the batcher's queue.", ["model"], registry=r)
        self.rejected = Counter("flowdance_queue_rejections", "Jobs refused with 503 because the queue was full (model: a batcher, or an endpoint's admission).", ["model"], registry=r)
        self.admitted = Gauge("flowdance_admitted_items", "Rows admitted at the door and not yet answered.", ["model"], registry=r)
        self.admission_wait = Gauge(
            "flowdance_admission_wait_seconds",
            "Estimated seconds for the rows admitted now to drain, at the mean row time plus 2 deviations: what the door compares with max_delay_ms, and the Retry-After-Ms of a refusal.",
            ["model"], registry=r,
        )
        self.admission_row_limit = Gauge(
            "flowdance_admission_row_limit",
            "Most rows in flight the door admits, learnt from the service's throughput (adaptive_limit); 0 before it has measured any.",
            ["model"], registry=r,
        )
        self.cache_entries = Gauge("flowdance_cache_entries", "Entries held by a cache.", ["cache"], registry=r)
        self.cache_bytes = Gauge("flowdance_cache_bytes", "Bytes held by a cache (memory: array bytes; disk: file sizes).", ["cache"], registry=r)
        # process_cpu_seconds_total, resident memory, open files: what a request costs the machine.
        ProcessCollector(registry=r)
        # (endpoint, method, status) -> its bound series; labels() locks and validates every call.
        self._series: dict[tuple[str, str, int], tuple] = {}

    def answered(self, endpoint: str, method: str, status: int, seconds: float) -> None:
        """Counts one answer of ``endpoint`` (a route template) to ``method`` with ``status``."""
        key = (endpoint, method, status)
        series = self._series.get(key)
        if series is None:
            failures = self.failures.labels(endpoint, str(status)) if status >= 400 else None
            series = self._series[key] = (self.requests.labels(endpoint, method, str(status)), failures, self.request_seconds.labels(endpoint))
        requests, failures, request_seconds = series
        requests.inc()
        if failures is not None:
            failures.inc()
        request_seconds.observe(seconds)

    def response(self) -> Response:
        return Response(generate_latest(self.registry), media_type=CONTENT_TYPE_LATEST)

    def install(self, app: FastAPI) -> None:
        """Count every request by its route template and status."""
        app.add_middleware(_RequestMetrics, metrics=self)


class _RequestMetrics:
    """Plain ASGI (BaseHTTPMiddleware would cost every request a task and a stream hand-off)."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = 500
        started = False

        async def send_and_note(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                status, started = message["status"], True
            await send(message)

        try:
            await self.app(scope, receive, send_and_note)
        except Exception:
            # Answered here rather than by Starlette's last-resort handler, which re-raises and so
            # closes the client's keep-alive connection, and which this counter would never see.
            log.exception("unhandled error on %s %s", scope["method"], scope["path"])
            status = 500
            if not started:
                await error_response(Request(scope), 500, "internal error (the service log has the details); please report it")(scope, receive, send)
        # The router writes the matched route into this same scope.
        self.metrics.answered(getattr(scope.get("route"), "path", "unmatched"), scope["method"], status, time.perf_counter() - start)
