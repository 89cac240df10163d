"""POST /tracks (register audio) and GET /tracks/{track_id} (its metadata and music embeddings)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response

from dance.music import FEATURE_VERSION
from flowdance_client import codec
from flowdance_client.proto import reward_pb2
from services.common import openapi
from services.common.app import require_ready
from services.common.errors import ApiError, read_body, reply_media
from services.reward.tracks import Track

# Raw audio bodies, for `curl --data-binary @song.wav -H 'Content-Type: audio/wav'`.
AUDIO_MEDIA = ("application/octet-stream", "audio/wav", "audio/x-wav", "audio/wave", "audio/flac", "audio/ogg", "audio/mpeg", "audio/mp4", "audio/aac", "audio/x-m4a")

router = APIRouter(tags=["tracks"])


def _info(track: Track, embeddings: bool) -> dict:
    values = {
        "track_id": track.track_id,
        "frames": track.frames,
        "bpm": float(track.music.bpm),
        "beats": track.music.beats,
        "fps": float(track.music.fps),
        "peaks": track.music.peaks,
        "filename": track.filename,
        "feature_version": FEATURE_VERSION,
    }
    if embeddings:
        values["embeddings"] = track.h
    return values


@router.post(
    "/tracks",
    dependencies=[Depends(require_ready)],
    openapi_extra=openapi.body(reward_pb2.TrackUpload, extra_media={m: {"schema": {"type": "string", "format": "binary"}} for m in AUDIO_MEDIA}),
    responses=openapi.answers(reward_pb2.TrackInfo, 400, 401, 413, 415, 422, 503),
    summary="Register a music track (kept in memory, and on disk with --track-store)",
)
async def register_track(request: Request, filename: str = Query("upload.wav", description="file name of a raw audio body (its extension and AIST music id help)")) -> Response:
    """Body: a TrackUpload (audio bytes, base64 in JSON, + filename), or the raw audio file with an
    audio/* or application/octet-stream Content-Type. The features and the music encoder run over
    every frame once; answers the TrackInfo (track_id, frames, bpm, beats, peaks, fps)."""
    service = request.app.state.service
    body, media = await read_body(request, service.settings.max_body_bytes, codec.MEDIA_TYPES + AUDIO_MEDIA)
    if media in codec.MEDIA_TYPES:
        values = await request.app.state.offload.decode(body, reward_pb2.TrackUpload, media)
        audio, name = values.get("audio", b""), values.get("filename") or filename
    else:
        audio, name = body, filename
    if not audio:
        raise ApiError(422, "no audio in the request: send the file's bytes")
    track = await service.register_track(audio, name)
    out = reply_media(request)
    return Response(await request.app.state.offload.encode(_info(track, False), reward_pb2.TrackInfo, out), media_type=out)


@router.get(
    "/tracks/{track_id}",
    responses=openapi.answers(reward_pb2.TrackInfo, 401, 404, 422),
    summary="A registered track's metadata, optionally with its per-frame music embeddings",
)
async def get_track(request: Request, track_id: str, embeddings: bool = Query(False, description="include the (T, 512) float32 h^m matrix")) -> Response:
    service = request.app.state.service
    track = await service.track(track_id)
    if track is None:
        kept = "the track store and " if service.store else ""
        raise ApiError(404, f"unknown track_id {track_id[:100]!r}: register the audio with POST /tracks ({kept}the cache keep the {service.tracks.capacity} most recently used)")
    out = reply_media(request)
    return Response(await request.app.state.offload.encode(_info(track, embeddings), reward_pb2.TrackInfo, out), media_type=out)
