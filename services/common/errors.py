"""Client and server errors, answered as ``flowdance.Error`` in the request's media type."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import HTTPConnection

from flowdance_client import codec
from flowdance_client.proto import common_pb2

log = logging.getLogger("flowdance.services")


class ApiError(Exception):
    """An answer other than 200: ``status`` and a message for the caller. Server side only; what a
    client raises for it is `flowdance_client.ServiceError` (message first)."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = headers or {}


def reply_media(request: HTTPConnection) -> str:
    """PROTOBUF when the request body was protobuf or the client accepts only protobuf, else JSON."""
    if codec.media_type(request.headers.get("content-type")) == codec.PROTOBUF:
        return codec.PROTOBUF
    accept = request.headers.get("accept", "")
    if codec.PROTOBUF in accept and codec.JSON not in accept:
        return codec.PROTOBUF
    return codec.JSON


# Routes of the Open Inference Protocol (KServe v2, services.reward.routers.v2) answer errors as
# its spec says, {"error": message} in JSON, which is what tritonclient and KServe clients read.
INFERENCE_PROTOCOL_PREFIX = "/v2"


def speaks_inference_protocol(path: str) -> bool:
    return path == INFERENCE_PROTOCOL_PREFIX or path.startswith(INFERENCE_PROTOCOL_PREFIX + "/")


def error_response(request: HTTPConnection, status: int, message: str, headers: dict[str, str] | None = None) -> Response:
    """The error in the form the path's protocol has: flowdance.Error, or {"error"} under /v2. Also
    used by the ASGI middlewares (auth, the door, metrics), so every refusal of a path has one form."""
    if speaks_inference_protocol(request.scope["path"]):
        return JSONResponse({"error": message}, status_code=status, headers=headers)
    media = reply_media(request)
    body = codec.encode({"status": status, "message": message}, common_pb2.Error, media)
    return Response(body, status_code=status, media_type=media, headers=headers)


def install_error_handlers(app: FastAPI) -> None:
    """Every error leaves as a flowdance.Error (unexpected exceptions become a logged 500 in the
    metrics middleware, services.common.metrics)."""

    @app.exception_handler(ApiError)
    async def _service_error(request: Request, exc: ApiError) -> Response:
        return error_response(request, exc.status, exc.message, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        return error_response(request, exc.status_code, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in exc.errors()
        )
        return error_response(request, 422, problems)



async def read_body(request: Request, limit: int, accepted: tuple[str, ...] | None = codec.MEDIA_TYPES) -> tuple[bytes, str]:
    """The request body and its media type: 415 for a type not in ``accepted`` (None: any type),
    413 over ``limit`` bytes."""
    media = codec.media_type(request.headers.get("content-type"))
    if accepted is not None and media not in accepted:
        raise ApiError(
            415, f"unsupported Content-Type {media or '(none)'!r}; send one of {', '.join(accepted)}"
        )
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ApiError(413, f"body of {declared} bytes is over the limit of {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise ApiError(413, f"body is over the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks), media
