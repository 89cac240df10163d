"""POST /streams and the /streams/ws WebSocket: the next frame of each of N frame streams -> the
rewards of (last frame, frame)."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Request, WebSocket
from fastapi.responses import Response

from flowdance_client.proto import reward_pb2
from services.common import openapi
from services.common.app import require_ready
from services.common.errors import ApiError, read_body
from services.common.validation import unprocessable
from services.common.websocket import serve_messages
from services.reward.query import parse_reward_query
from services.reward.streams import MAX_STREAM_ID_CHARS, UnknownStreams

router = APIRouter(tags=["reward"])
MUSIC_FIELDS = ("windows", "track_ids", "track_frames")
SOCKET_PATH = "/streams/ws"


def _stream_ids(values: dict[str, Any], n: int) -> list[str]:
    ids = list(values.get("stream_ids", []))
    if len(ids) != n:
        raise unprocessable(f"stream_ids has {len(ids)} ids but frames has {n} frames: give one stream id per frame")
    bad = [i for i, sid in enumerate(ids) if not 1 <= len(sid) <= MAX_STREAM_ID_CHARS]
    if bad:
        raise unprocessable(f"stream_ids[{bad[0]}] has {len(ids[bad[0]])} characters; stream ids need 1 to {MAX_STREAM_ID_CHARS}")
    if len(set(ids)) != n:
        twice = next(sid for sid in ids if ids.count(sid) > 1)
        raise unprocessable(f"stream id {twice[:MAX_STREAM_ID_CHARS]!r} appears more than once; each frame of a request belongs to another stream")
    return ids


def _explicit_previous(values: dict[str, Any], frames: np.ndarray) -> dict[int, np.ndarray]:
    """Row -> the previous frame the request gives for it (checked like the frames by parse_reward_query)."""
    rows = np.asarray(values.get("previous_rows", []), dtype=np.int64).reshape(-1)
    previous = values.get("previous")
    if previous is None:
        if len(rows):
            raise unprocessable(f"previous_rows names {len(rows)} rows but no previous frames were given")
        return {}
    if previous.dtype != np.uint8 or previous.ndim != 4 or previous.shape[1:] != frames.shape[1:]:
        raise unprocessable(f"previous must be uint8 with the frames' shape (M, {', '.join(map(str, frames.shape[1:]))}), got {previous.dtype} {list(previous.shape)}")
    if len(previous) != len(rows):
        raise unprocessable(f"previous holds {len(previous)} frames but previous_rows names {len(rows)} rows")
    if len(rows) and (rows.min() < 0 or rows.max() >= len(frames) or len(set(rows.tolist())) != len(rows)):
        raise unprocessable(f"previous_rows must be distinct rows in [0, {len(frames)}), got {rows.tolist()[:16]}")
    return {int(row): frame for row, frame in zip(rows, previous)}


async def _step(app: Any, body: bytes, media: str) -> bytes:
    """One step of N frame streams: the encoded StreamRequest ``body`` -> the encoded RewardResponse.
    ApiError (or QueueFull) for what the caller is answered instead."""
    service = app.state.service
    values = await app.state.offload.decode(body, reward_pb2.StreamRequest, media)
    frames = values.get("frames")
    if frames is None or frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        got = "nothing" if frames is None else f"{frames.dtype} {list(frames.shape)}"
        raise unprocessable(f"frames must be uint8 RGB of shape (N, H, W, 3), got {got}")
    ids = _stream_ids(values, len(frames))
    explicit = _explicit_previous(values, frames)
    try:
        previous = service.streams.previous(ids, frames, explicit)
    except UnknownStreams as exc:
        shown = ", ".join(exc.stream_ids[:8]) + (f" and {len(exc.stream_ids) - 8} more" if len(exc.stream_ids) > 8 else "")
        why = "new, expired or restarted"
        if exc.resized:
            # A stream keeps one frame size: a pair of two sizes has no flow.
            sid, shape = next(iter(exc.resized.items()))
            others = f" (and {len(exc.resized) - 1} more)" if len(exc.resized) > 1 else ""
            why += f"; or of another size: the last frame of {sid}{others} is {shape[1]}x{shape[0]}, the new one {frames.shape[2]}x{frames.shape[1]}"
        raise ApiError(409, f"unknown stream(s) {shown}: this service holds no last frame of theirs ({why}); resend the step with their previous frame in previous + previous_rows") from None
    music = {name: values[name] for name in MUSIC_FIELDS if name in values}
    query = parse_reward_query({"frames_a": previous, "frames_b": frames, **music}, window=service.encoders.info.window, max_items=service.settings.queue_size, check_size=service.flow.check_size)
    reply = await service.score(query)
    service.streams.advance(ids, frames)
    service.count_streams()
    return await app.state.offload.encode(reply, reward_pb2.RewardResponse, media)


@router.post(
    "/streams",
    dependencies=[Depends(require_ready)],
    openapi_extra=openapi.body(reward_pb2.StreamRequest),
    responses=openapi.answers(reward_pb2.RewardResponse, 400, 401, 404, 409, 413, 415, 422, 502, 503),
    summary="Reward of the next frame of N frame streams (the service keeps each stream's last frame)",
)
async def stream_step(request: Request) -> Response:
    """frames uint8 (N, H, W, 3), one per stream_ids; music as in POST /reward (windows, or
    track_ids + track_frames). Answers similarity (N,) of each (stream's last frame, frame) pair,
    and keeps the frames as the streams' last. 409 lists the streams whose last frame the service
    does not hold: resend that step with their previous frame in previous + previous_rows."""
    body, media = await read_body(request, request.app.state.settings.max_body_bytes)
    return Response(await _step(request.app, body, media), media_type=media)


@router.websocket(SOCKET_PATH)
async def stream_socket(websocket: WebSocket) -> None:
    """POST /streams over one WebSocket: each message a StreamRequest (binary: protobuf, text:
    JSON), each answer its RewardResponse in the same form, or a text message
    ``{"error": {"status", "message"[, "retry_after_ms"]}}`` with the status POST /streams would
    have answered; the connection stays open after an error. Messages are answered in order."""
    await serve_messages(websocket, SOCKET_PATH, _step)
