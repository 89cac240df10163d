"""POST /reward and the /reward/ws WebSocket: motion + music of N steps -> N cosine similarities."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request, WebSocket
from fastapi.responses import Response

from flowdance_client.proto import reward_pb2
from services.common import openapi
from services.common.app import require_ready
from services.common.errors import read_body
from services.common.websocket import serve_messages
from services.reward.query import parse_reward_query

router = APIRouter(tags=["reward"])
SOCKET_PATH = "/reward/ws"


async def _score(app: Any, body: bytes, media: str) -> bytes:
    """The encoded RewardRequest ``body`` -> the encoded RewardResponse."""
    service = app.state.service
    values = await app.state.offload.decode(body, reward_pb2.RewardRequest, media)
    query = parse_reward_query(values, window=service.encoders.info.window, max_items=service.settings.queue_size, check_size=service.flow.check_size)
    reply = await service.score(query)
    return await app.state.offload.encode(reply, reward_pb2.RewardResponse, media)


@router.post(
    "/reward",
    dependencies=[Depends(require_ready)],
    openapi_extra=openapi.body(reward_pb2.RewardRequest),
    responses=openapi.answers(reward_pb2.RewardResponse, 400, 401, 404, 413, 415, 422, 502, 503),
    summary="Reward of N steps: cos(z_flow, z_music)",
)
async def reward(request: Request) -> Response:
    """Motion: frames_a + frames_b (uint8 (N, H, W, 3) each) or flows ((N, 2, H, W), any H x W,
    pixels per frame). Music: windows ((N, 2w+1, 35) raw features) or track_ids + track_frames
    (tracks from POST /tracks). Answers similarity (N,) and, with return_embeddings, z_flow,
    z_music, h_flow, h_music (N, 512)."""
    body, media = await read_body(request, request.app.state.settings.max_body_bytes)
    return Response(await _score(request.app, body, media), media_type=media)


@router.websocket(SOCKET_PATH)
async def reward_socket(websocket: WebSocket) -> None:
    """POST /reward over one WebSocket, for a simulator that scores a step at a time: each message
    a RewardRequest (binary: protobuf, text: JSON), each answer its RewardResponse in the same
    form, or a text message ``{"error": {"status", "message"[, "retry_after_ms"]}}`` with the
    status POST /reward would have answered; the connection stays open after an error. Messages
    are answered in order."""
    await serve_messages(websocket, SOCKET_PATH, _score)
