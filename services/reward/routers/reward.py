"""POST /reward: motion + music of N steps -> N cosine similarities."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from flowdance_client.proto import reward_pb2
from services.common import openapi
from services.common.app import require_ready
from services.common.errors import read_body
from services.reward.query import parse_reward_query

router = APIRouter(tags=["reward"])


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
    service = request.app.state.service
    offload = request.app.state.offload
    settings = service.settings
    body, media = await read_body(request, settings.max_body_bytes)
    values = await offload.decode(body, reward_pb2.RewardRequest, media)
    query = parse_reward_query(values, window=service.encoders.info.window, max_items=settings.queue_size, check_size=service.flow.check_size)
    reply = await service.score(query)
    return Response(await offload.encode(reply, reward_pb2.RewardResponse, media), media_type=media)
