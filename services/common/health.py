"""/healthz, /readyz and /metrics, the same on every service."""

from __future__ import annotations

from collections.abc import Callable

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse, Response

from flowdance_client import codec
from flowdance_client.proto import common_pb2
from services.common import openapi
from services.common.errors import reply_media


class Readiness:
    """Whether the service may take work: ``serving`` once its models are loaded and warmed up,
    ``ready`` (what /readyz says) when also none of the services it depends on is down."""

    def __init__(self) -> None:
        self.serving = False
        self._status = "warming up"
        self._detail = ""
        self._outages: dict[str, str] = {}
        self._before_ready: list[Callable[[], None]] = []

    def before_ready(self, hook: Callable[[], None]) -> None:
        """Run ``hook`` when warm-up has finished, before the service says it is ready."""
        self._before_ready.append(hook)

    def set_ready(self, detail: str) -> None:
        for hook in self._before_ready:
            hook()
        self.serving, self._status, self._detail = True, "ready", detail

    def set_failed(self, detail: str) -> None:
        self.serving, self._status, self._detail = False, "failed", detail

    def set_outage(self, name: str, problem: str | None) -> None:
        """``problem`` while the dependency ``name`` is down, None once it is back."""
        if problem is None:
            self._outages.pop(name, None)
        else:
            self._outages[name] = problem

    def outage(self, name: str) -> str | None:
        return self._outages.get(name)

    @property
    def ready(self) -> bool:
        return self.serving and not self._outages

    @property
    def status(self) -> str:
        return "degraded" if self.serving and self._outages else self._status

    @property
    def detail(self) -> str:
        return "; ".join([*self._outages.values(), self._detail] if self._outages else [self._detail])


def _health(request: Request, status: str, ready: bool, detail: str, code: int) -> Response:
    media = reply_media(request)
    values = {"status": status, "ready": ready, "detail": detail}
    return Response(codec.encode(values, common_pb2.Health, media), status_code=code, media_type=media)


router = APIRouter(tags=["health"])


@router.get("/healthz", responses=openapi.answers(common_pb2.Health), summary="The process is alive (never needs auth)")
async def healthz(request: Request) -> Response:
    return _health(request, "alive", request.app.state.readiness.ready, "", 200)


@router.get(
    "/readyz",
    responses={**openapi.answers(common_pb2.Health, 401), 503: openapi.message_answer(common_pb2.Health, "flowdance.Health: not ready (warming up, failed, or a service it depends on is down)")},
    summary="200 once the models are loaded and warmed up and the services it depends on answer, else 503",
)
async def readyz(request: Request) -> Response:
    readiness: Readiness = request.app.state.readiness
    return _health(request, readiness.status, readiness.ready, readiness.detail, 200 if readiness.ready else 503)


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses={200: {"description": "Prometheus text exposition format", "content": {"text/plain": {"schema": {"type": "string"}}}}, **openapi.errors(401)},
    summary="Prometheus metrics (text exposition format)",
)
async def metrics(request: Request) -> Response:
    return request.app.state.metrics.response()
