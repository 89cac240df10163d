"""/healthz, /readyz and /metrics, the same on every service."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from proto import common_pb2
from services.common import codec, openapi
from services.common.errors import reply_media


class Readiness:
    """Whether the service may take work: set once its models are loaded and warmed up."""

    def __init__(self) -> None:
        self.ready = False
        self.status = "warming up"
        self.detail = ""

    def set_ready(self, detail: str) -> None:
        self.ready, self.status, self.detail = True, "ready", detail

    def set_failed(self, detail: str) -> None:
        self.ready, self.status, self.detail = False, "failed", detail


def _health(request: Request, status: str, ready: bool, detail: str, code: int) -> Response:
    media = reply_media(request)
    values = {"status": status, "ready": ready, "detail": detail}
    return Response(codec.encode(values, common_pb2.Health, media), status_code=code, media_type=media)


router = APIRouter(tags=["health"])


@router.get("/healthz", responses=openapi.answers(common_pb2.Health), summary="The process is alive (never needs auth)")
async def healthz(request: Request) -> Response:
    return _health(request, "alive", request.app.state.readiness.ready, "", 200)


@router.get("/readyz", responses=openapi.answers(common_pb2.Health, 503), summary="200 once the models are loaded and warmed up, else 503")
async def readyz(request: Request) -> Response:
    readiness: Readiness = request.app.state.readiness
    return _health(request, readiness.status, readiness.ready, readiness.detail, 200 if readiness.ready else 503)


@router.get("/metrics", summary="Prometheus metrics (text exposition format)")
async def metrics(request: Request) -> Response:
    return request.app.state.metrics.response()
