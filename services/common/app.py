"""The FastAPI skeleton both services share: errors, auth, metrics, health, OpenAPI."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import Response
from google.protobuf.message import Message

from services.common import openapi
from services.common.admission import Door, busy_response
from services.common.auth import BearerAuth, open_paths
from services.common.batcher import QueueFull
from services.common.errors import ApiError, install_error_handlers
from services.common.health import Readiness
from services.common.health import router as health_router
from services.common.metrics import ServiceMetrics
from services.common.offload import Offload
from services.common.settings import ServiceSettings
from services.common.threads import worker_pool


def service_app(
    *,
    title: str,
    description: str,
    settings: ServiceSettings,
    lifespan: Callable[[FastAPI], AbstractAsyncContextManager[None]],
    messages: list[type[Message]],
) -> FastAPI:
    """A FastAPI app with state.settings, state.metrics, state.readiness, state.offload (body
    decoding and encoding off the event loop), state.doors (path -> Admission checked before a POST
    is routed, services.common.admission.Door) and the health router."""

    @asynccontextmanager
    async def with_offload(app: FastAPI) -> AsyncIterator[None]:
        # asyncio.to_thread's work (decoding, resizing, audio) on threads that yield to the loop.
        asyncio.get_running_loop().set_default_executor(worker_pool("flowdance-worker"))
        app.state.offload.start()
        try:
            async with lifespan(app):
                yield
        finally:
            app.state.offload.stop()

    app = FastAPI(title=title, description=description, version="0.1.0", lifespan=with_offload)
    app.state.offload = Offload()
    app.state.settings = settings
    app.state.metrics = ServiceMetrics()
    app.state.readiness = Readiness()
    install_error_handlers(app)

    @app.exception_handler(QueueFull)
    async def _queue_full(request: Request, exc: QueueFull) -> Response:
        return busy_response(request, exc, settings.retry_after_s)

    # Innermost of the middlewares, so that auth answers first and the metrics count its refusals.
    app.state.doors = {}
    app.add_middleware(Door, doors=app.state.doors, retry_after_s=settings.retry_after_s)
    if settings.api_key:
        app.add_middleware(BearerAuth, api_key=settings.api_key, open_paths=open_paths(settings.open_probes))
    # Added last, so outermost: it also counts the answers of the auth middleware.
    app.state.metrics.install(app)
    app.include_router(health_router)
    openapi.install(app, messages, open_paths(settings.open_probes) if settings.api_key else None)
    return app


async def require_ready(request: Request) -> None:
    """Dependency of the work endpoints: 503 with Retry-After until the service is warmed up."""
    check_ready(request.app)


def check_ready(app: FastAPI) -> None:
    """ApiError 503 with Retry-After unless the service is warmed up."""
    readiness: Readiness = app.state.readiness
    if not readiness.serving:
        retry = str(app.state.settings.retry_after_s)
        raise ApiError(503, f"service is not ready ({readiness.status}) {readiness.detail}".strip(), {"Retry-After": retry})
