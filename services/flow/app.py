"""The flow service's FastAPI app."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI

from flowdance_client.proto import flow_pb2
from services.common.admission import Admission
from services.common.app import service_app
from services.common.flow_estimator import FlowEstimator
from services.flow.routers import flow as flow_router
from services.flow.settings import FlowSettings


def create_app(settings: FlowSettings | None = None, estimator: FlowEstimator | None = None) -> FastAPI:
    """The app; ``estimator`` defaults to one built from the settings at start-up (a FlowError
    for a bad backend or options stops the start)."""
    settings = settings or FlowSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        runtime = estimator or build_estimator(settings, upstream=lambda: app.state.admission.in_flight)
        app.state.estimator = runtime
        runtime.start(app.state.metrics)
        try:
            await asyncio.to_thread(runtime.warm_up)
            app.state.readiness.set_ready(runtime.description)
            yield
        finally:
            runtime.stop()

    app = service_app(
        title="flowdance flow service",
        description="Optical flow of frame pairs over a dance.flow backend, micro-batched.",
        settings=settings,
        lifespan=lifespan,
        messages=[flow_pb2.FlowRequest, flow_pb2.FlowResponse],
    )
    app.state.admission = Admission.for_service("flow", settings, app.state.metrics)
    app.state.doors["/flow"] = app.state.admission
    app.include_router(flow_router.router)
    return app


def build_estimator(settings: FlowSettings, upstream: Callable[[], int] | None = None) -> FlowEstimator:
    """The estimator the settings describe; raises dance.flow.FlowError for a bad backend.
    ``upstream``: rows admitted and not yet answered (batches wait only while more may come)."""
    return FlowEstimator(
        settings.flow_backend,
        settings.flow_options,
        max_batch=settings.max_batch,
        max_wait_ms=settings.max_wait_ms,
        queue_size=settings.queue_size,
        upstream=upstream,
    )
