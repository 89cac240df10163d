"""GET /model: which reward model export the service runs."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from flowdance_client import codec
from flowdance_client.proto import reward_pb2
from services.common import openapi
from services.common.errors import reply_media

router = APIRouter(tags=["model"])


@router.get(
    "/model",
    responses=openapi.answers(reward_pb2.ModelInfo, 401),
    summary="The export being served: its fingerprint (a hash of the ONNX files), shapes and execution providers",
)
async def model(request: Request) -> Response:
    """Available from start-up, before warm-up ends: the model is loaded by then. Clients record
    the fingerprint with what they train and check it when they score or feed a policy."""
    media = reply_media(request)
    return Response(codec.encode(request.app.state.service.encoders.identity(), reward_pb2.ModelInfo, media), media_type=media)
