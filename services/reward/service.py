"""What the reward service does, behind its routers: scoring, track registration, warm-up."""

from __future__ import annotations

import asyncio
import hashlib
import tempfile
from pathlib import Path

import numpy as np

from clients.rl.reward_client import FlowClient, ServiceError as FlowServiceError
from dance.flow import FlowError
from dance.music import N_FEATURES, MusicError, music_features, tempo_prior
from dance.reward.preprocess import prepare_flow
from dance.reward.windows import track_windows
from services.common.batcher import MicroBatcher
from services.common.errors import ServiceError
from services.common.metrics import ServiceMetrics
from services.flow.estimator import FlowEstimator
from services.reward.query import RewardQuery
from services.reward.scorer import Scorer
from services.reward.settings import RewardSettings
from services.reward.tracks import Track, TrackCache

TRACK_ID_CHARS = 32
# Keeps the zero vector's cosine at 0 instead of NaN.
COSINE_EPS = 1e-12


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine similarity of (N, D) arrays -> (N,) float32."""
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return (np.sum(a * b, axis=1) / np.maximum(norms, COSINE_EPS)).astype(np.float32)


def track_id(audio: bytes, filename: str) -> str:
    """Content hash of the audio and of the tempo prior its name implies (which changes the beats)."""
    digest = hashlib.sha256(audio)
    digest.update(f"|prior={tempo_prior(filename)}".encode())
    return digest.hexdigest()[:TRACK_ID_CHARS]


class RemoteFlow:
    """Frame pairs -> flow through the flow service (blocking client calls on worker threads)."""

    def __init__(self, url: str, api_key: str | None, wait_s: float) -> None:
        self.url = url
        self.description = f"flow service {url}"
        self._client = FlowClient(url, api_key=api_key)
        self._wait_s = wait_s

    def start(self, metrics: ServiceMetrics) -> None:
        """Nothing to start: the flow service batches and counts its own work."""

    def stop(self) -> None:
        self._client.close()

    def warm_up(self) -> None:
        self._client.wait_ready(self._wait_s)

    async def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        try:
            return await asyncio.to_thread(self._client.flow, frames_a, frames_b)
        except FlowServiceError as exc:
            raise ServiceError(502, f"the flow service at {self.url} failed: {exc}") from None


class RewardService:
    """The encoders behind two micro-batchers, the flow source and the track cache."""

    def __init__(self, scorer: Scorer, settings: RewardSettings, metrics: ServiceMetrics) -> None:
        self.scorer = scorer
        self.settings = settings
        batching = {"max_batch": settings.max_batch, "max_wait_ms": settings.max_wait_ms, "queue_size": settings.queue_size, "metrics": metrics}
        self.flow_encoder = MicroBatcher("flow_encoder", scorer.encode_flow, **batching)
        self.music_encoder = MicroBatcher("music_encoder", scorer.encode_music, **batching)
        self.tracks = TrackCache(settings.track_cache_size)
        self._metrics = metrics
        if settings.flow_url:
            self.flow: FlowEstimator | RemoteFlow = RemoteFlow(settings.flow_url, settings.api_key, settings.flow_wait_s)
        else:
            self.flow = FlowEstimator(settings.flow_backend, settings.flow_options, max_batch=settings.max_batch, max_wait_ms=settings.max_wait_ms, queue_size=settings.queue_size)

    def describe(self) -> str:
        return f"{self.scorer.info.describe()} on {self.scorer.providers[0]}; {self.flow.description}"

    def start(self) -> None:
        self.flow_encoder.start()
        self.music_encoder.start()
        self.flow.start(self._metrics)

    def stop(self) -> None:
        self.flow_encoder.stop()
        self.music_encoder.stop()
        self.flow.stop()

    def warm_up(self) -> None:
        """A full batch through each encoder and one pair through the flow source (blocking)."""
        info = self.scorer.info
        size, batch = info.input_size, self.settings.max_batch
        self.flow_encoder.run_sync(np.zeros((batch, 2, size, size), np.float32))
        self.music_encoder.run_sync(np.zeros((batch, 2 * info.window + 1, N_FEATURES), np.float32))
        self.flow.warm_up()

    def _track_rows(self, query: RewardQuery) -> tuple[np.ndarray, np.ndarray]:
        """Cached (h, z) rows of the query's track references; 404 unknown track, 422 bad frame."""
        h = np.empty((query.n, self.scorer.info.embed_dim), np.float32)
        z = np.empty_like(h)
        for i, (tid, frame) in enumerate(zip(query.track_ids, query.track_frames)):
            track = self.tracks.get(tid)
            if track is None:
                raise ServiceError(404, f"unknown track_id {tid!r} (item {i}); register the audio with POST /tracks first")
            if not 0 <= frame < track.frames:
                raise ServiceError(422, f"track_frames[{i}] = {frame} is outside track {tid} (frames 0..{track.frames - 1})")
            h[i], z[i] = track.h[frame], track.z[frame]
        return h, z

    async def _motion(self, query: RewardQuery) -> tuple[np.ndarray, np.ndarray]:
        if query.flows is not None:
            flows = query.flows
        else:
            try:
                flows = await self.flow.estimate(query.frames_a, query.frames_b)
            except FlowError as exc:
                raise ServiceError(422, f"flow backend refused the frames: {exc}") from None
        prepared = await asyncio.to_thread(prepare_flow, flows, self.scorer.info.input_size)
        return await self.flow_encoder.run(prepared)

    async def score(self, query: RewardQuery) -> dict[str, np.ndarray]:
        """similarity (N,) and, when asked for, z_flow, z_music, h_flow, h_music (N, D)."""
        self.flow_encoder.check_room(query.n)
        if query.windows is not None:
            self.music_encoder.check_room(query.n)
            (h_flow, z_flow), (h_music, z_music) = await asyncio.gather(self._motion(query), self.music_encoder.run(query.windows))
        else:
            h_music, z_music = self._track_rows(query)
            h_flow, z_flow = await self._motion(query)
        reply = {"similarity": cosine(z_flow, z_music)}
        if query.return_embeddings:
            reply.update(z_flow=z_flow, z_music=z_music, h_flow=h_flow, h_music=h_music)
        return reply

    async def register_track(self, audio: bytes, filename: str) -> Track:
        """Features of the audio and the music encoder over every frame, cached by content hash."""
        tid = track_id(audio, filename)
        cached = self.tracks.get(tid)
        if cached is not None:
            return cached
        music = await asyncio.to_thread(_features_of_bytes, audio, filename)
        parts = []
        # One max_batch chunk at a time, so per-step requests interleave with a long track.
        for chunk in track_windows(music.features, self.scorer.info.window, self.settings.max_batch):
            parts.append(await self.music_encoder.run(chunk))
        h = np.concatenate([p[0] for p in parts])
        z = np.concatenate([p[1] for p in parts])
        track = Track(track_id=tid, filename=filename, music=music, h=h, z=z)
        self.tracks.put(track)
        return track


def _features_of_bytes(audio: bytes, filename: str):
    """dance.music features of uploaded bytes (written to a temporary file under their own name,
    which keeps the decoder's format guess and the AIST tempo prior); 422 for unreadable audio."""
    name = Path(filename).name or "upload.wav"
    with tempfile.TemporaryDirectory(prefix="flowdance-track-") as folder:
        path = Path(folder) / name
        path.write_bytes(audio)
        try:
            return music_features(path)
        except MusicError as exc:
            raise ServiceError(422, f"cannot read the uploaded audio {name!r}: {exc}".replace(str(path), name)) from None
