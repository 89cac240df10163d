"""POST /flow: a batch of frame pairs -> their optical flow."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from dance.flow import FlowError
from flowdance_client.proto import flow_pb2
from services.common import openapi
from services.common.app import require_ready
from services.common.errors import ApiError, read_body
from services.common.validation import frame_pairs

FLOW_DTYPES = ("float32", "float16")

router = APIRouter(tags=["flow"])


@router.post(
    "/flow",
    dependencies=[Depends(require_ready)],
    openapi_extra=openapi.body(flow_pb2.FlowRequest),
    responses=openapi.answers(flow_pb2.FlowResponse, 400, 401, 413, 415, 422, 503),
    summary="Optical flow of N frame pairs",
)
async def flow(request: Request) -> Response:
    """frames_a, frames_b: uint8 (N, H, W, 3) RGB; dtype "float32" (default) or "float16".
    Answers flow (N, 2, H, W), (x, y) in pixels per frame from frames_a to frames_b."""
    settings = request.app.state.settings
    offload = request.app.state.offload
    estimator = request.app.state.estimator
    body, media = await read_body(request, settings.max_body_bytes)
    values = await offload.decode(body, flow_pb2.FlowRequest, media)
    dtype = values.get("dtype") or "float32"
    if dtype not in FLOW_DTYPES:
        raise ApiError(422, f"dtype must be one of {', '.join(FLOW_DTYPES)}, got {dtype[:50]!r}")
    frames_a, frames_b = frame_pairs(values.get("frames_a"), values.get("frames_b"), settings.queue_size, estimator.check_size)
    with request.app.state.admission.admit(len(frames_a)):
        try:
            result = await estimator.estimate(frames_a, frames_b)
        except FlowError as exc:
            raise ApiError(422, f"flow backend refused the frames: {exc}") from None
    reply = await offload.encode({"flow": result.astype(dtype)}, flow_pb2.FlowResponse, media)
    return Response(reply, media_type=media)
