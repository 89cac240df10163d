"""What the reward service does, behind its routers: scoring, track registration, warm-up."""

from __future__ import annotations

import asyncio
import logging
import tempfile
from typing import Protocol

import httpx
import numpy as np

from dance.flow import FlowError
from dance.music import N_FEATURES, MusicError, MusicFeatures, music_features, tempo_prior
from dance.music import warm_up as warm_up_music
from dance.reward.preprocess import needs_resize, prepare_flow
from dance.reward.runtime import OnnxEncoders, ScoreError, Track, similarity, track_id, track_rows
from dance.reward.windows import track_windows
from flowdance_client import FlowClient
from flowdance_client import ServiceError as FlowServiceError
from flowdance_client import ServiceUnavailable as FlowUnavailable
from services.common.admission import Admission
from services.common.batcher import MicroBatcher, QueueFull
from services.common.errors import ApiError
from services.common.flow_estimator import FlowEstimator
from services.common.health import Readiness
from services.common.metrics import ServiceMetrics
from services.common.validation import SizeCheck
from services.reward.query import RewardQuery
from services.reward.settings import RewardSettings
from services.reward.streams import StreamStore
from services.reward.tracks import TrackCache, TrackStorage, TrackStore
from services.reward.upload import decode_audio, safe_filename

log = logging.getLogger("flowdance.services.reward")

# The reward service's own calls to the flow service give up after this, so that an outage is
# answered 503 at once and the caller's client does the waiting (with its own, longer deadline).
FLOW_RETRY_S = 2.0
FLOW_PROBE_TIMEOUT_S = 2.0
MIB = 2**20


class RemoteFlow:
    """Frame pairs -> flow through the flow service (blocking client calls on worker threads);
    tells ``readiness`` while the flow service is down."""

    check_size: SizeCheck | None = None  # the flow service checks sizes against its own backend

    def __init__(self, url: str, api_key: str | None, wait_s: float, check_s: float, readiness: Readiness, retry_after_s: int) -> None:
        self.url = url
        self.description = f"flow service {url}"
        self._client = FlowClient(url, api_key=api_key, retry_deadline_s=FLOW_RETRY_S)
        self._probe = httpx.AsyncClient(base_url=url, timeout=FLOW_PROBE_TIMEOUT_S, headers={"Authorization": f"Bearer {api_key}"} if api_key else None)
        self._wait_s = wait_s
        self._check_s = check_s
        self._readiness = readiness
        self._retry = {"Retry-After": str(retry_after_s)}
        self._watcher: asyncio.Task | None = None

    def start(self, metrics: ServiceMetrics) -> None:
        """The flow service batches and counts its own work; here only its health is watched."""

    def start_watching(self) -> None:
        self._watcher = asyncio.create_task(self._watch())

    def stop(self) -> None:
        if self._watcher is not None:
            self._watcher.cancel()
        self._client.close()

    def warm_up(self) -> None:
        self._client.wait_ready(self._wait_s)

    async def _watch(self) -> None:
        while True:
            try:
                response = await self._probe.get("/readyz")
                problem = None if response.status_code == 200 else f"flow service {self.url} not ready (HTTP {response.status_code})"
            except httpx.HTTPError as exc:
                problem = f"flow service {self.url} unreachable ({type(exc).__name__})"
            if problem != self._readiness.outage("flow"):
                (log.warning if problem else log.info)("%s", problem or f"flow service {self.url} is back")
            self._readiness.set_outage("flow", problem)
            await asyncio.sleep(self._check_s)

    async def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        problem = self._readiness.outage("flow")
        if problem:
            raise ApiError(503, f"{problem}; retry later (frames need it; flows do not)", self._retry)
        try:
            return await asyncio.to_thread(self._client.flow, frames_a, frames_b)
        except FlowUnavailable as exc:
            self._readiness.set_outage("flow", f"flow service {self.url} unavailable")
            raise ApiError(503, f"the flow service at {self.url} is unavailable: {exc}; retry later", self._retry) from None
        except FlowServiceError as exc:
            if exc.status in (413, 422):
                raise ApiError(exc.status, f"the flow service refused the frames: {exc}") from None
            raise ApiError(502, f"the flow service at {self.url} failed: {exc}", self._retry) from None


class FlowSource(Protocol):
    """Where frame pairs get their flow: a FlowEstimator in this process, the flow service over HTTP
    (RemoteFlow), or the flow deployment of a Ray Serve application (services.cluster.app)."""

    check_size: SizeCheck | None
    description: str

    def start(self, metrics: ServiceMetrics) -> None: ...

    def stop(self) -> None: ...

    def warm_up(self) -> None:
        """Blocking: called from a worker thread."""

    async def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray: ...


class RewardService:
    """The encoders behind two micro-batchers, admission at the door, the flow source and the tracks."""

    def __init__(
        self, encoders: OnnxEncoders, settings: RewardSettings, metrics: ServiceMetrics, readiness: Readiness,
        flow: FlowSource | None = None, store: TrackStorage | None = None,
    ) -> None:
        """``flow`` and ``store`` replace what the settings would give (flow_url or flow_backend;
        track_store), for a service whose flow and tracks live elsewhere (services.cluster)."""
        self.encoders = encoders
        self.settings = settings
        self.admission = Admission.for_service("reward", settings, metrics)
        # A batch waits for more rows only while other admitted requests could bring them.
        batching = {"max_batch": settings.max_batch, "max_wait_ms": settings.max_wait_ms, "queue_size": settings.queue_size, "upstream": self._admitted_rows}
        self.flow_encoder = MicroBatcher("flow_encoder", encoders.encode_flow, metrics=metrics, **batching)
        self.music_encoder = MicroBatcher("music_encoder", encoders.encode_music, metrics=metrics, **batching)
        self.tracks = TrackCache(settings.track_cache_size, int(settings.track_cache_mb * MIB))
        self.streams = StreamStore(settings.stream_slots, int(settings.stream_cache_mb * MIB), settings.stream_ttl_s)
        if store is None and settings.track_store:
            store = TrackStore(settings.track_store / encoders.fingerprint, int(settings.track_store_mb * MIB))
        self.store = store
        self._registering = 0
        self._metrics = metrics
        self._retry = {"Retry-After": str(settings.retry_after_s)}
        if flow is not None:
            self.flow: FlowSource = flow
        elif settings.flow_url:
            self.flow = RemoteFlow(settings.flow_url, settings.api_key, settings.flow_wait_s, settings.flow_check_s, readiness, settings.retry_after_s)
        else:
            self.flow = FlowEstimator(settings.flow_backend, settings.flow_options, **batching)

    def _admitted_rows(self) -> int:
        return self.admission.in_flight

    def describe(self) -> str:
        store = f"; tracks stored in {self.store.location}" if self.store else ""
        providers = ", ".join(self.encoders.active_providers)
        return f"{self.encoders.info.describe()} (fingerprint {self.encoders.fingerprint}) on {providers}; {self.flow.description}{store}"

    def start(self) -> None:
        self.flow_encoder.start()
        self.music_encoder.start()
        self.flow.start(self._metrics)

    def stop(self) -> None:
        self.flow_encoder.stop()
        self.music_encoder.stop()
        self.flow.stop()

    def warm_up(self) -> None:
        """A full batch through each encoder, one pair through the flow source and the music
        features' compiled code (`dance.music.warm_up`), blocking."""
        info = self.encoders.info
        size, batch = info.input_size, self.settings.max_batch
        self.flow_encoder.run_sync(np.zeros((batch, 2, size, size), np.float32))
        self.music_encoder.run_sync(np.zeros((batch, 2 * info.window + 1, N_FEATURES), np.float32))
        self.flow.warm_up()
        warm_up_music()
        # Here, on a worker thread, not in start(): a shared store answers over the network.
        if self.store is not None:
            self._count_store()

    def _gauge_cache(self, cache: str, entries: int, nbytes: int) -> None:
        self._metrics.cache_entries.labels(cache).set(entries)
        self._metrics.cache_bytes.labels(cache).set(nbytes)

    def _count_cache(self) -> None:
        self._gauge_cache("tracks_memory", len(self.tracks), self.tracks.nbytes)

    def count_streams(self) -> None:
        self._gauge_cache("streams", len(self.streams), self.streams.nbytes)

    def _count_store(self) -> None:
        self._gauge_cache(self.store.kind, *self.store.usage())

    def _keep(self, track: Track) -> None:
        """The track into the store, and the store's gauges (blocking)."""
        self.store.save(track)
        self._count_store()

    async def track(self, track_id: str) -> Track | None:
        """A registered track from memory, else from the track store; None when neither has it."""
        track = self.tracks.get(track_id)
        if track is None and self.store is not None:
            track = await asyncio.to_thread(self.store.load, track_id)
            if track is not None:
                self.tracks.put(track)
                self._count_cache()
        return track

    async def _track_rows(self, query: RewardQuery) -> tuple[np.ndarray, np.ndarray]:
        """Cached (h, z) rows of the query's track references; 404 unknown track, 422 bad frame."""
        tracks = {tid: await self.track(tid) for tid in dict.fromkeys(query.track_ids)}
        try:
            return track_rows(tracks, query.track_ids, query.track_frames, self.encoders.info.embed_dim)
        except ScoreError as exc:
            raise ApiError(exc.status, str(exc)) from None

    async def _motion(self, query: RewardQuery) -> tuple[np.ndarray, np.ndarray]:
        if query.flows is not None:
            flows = query.flows
        else:
            try:
                flows = await self.flow.estimate(query.frames_a, query.frames_b)
            except FlowError as exc:
                raise ApiError(422, f"flow backend refused the frames: {exc}") from None
        size = self.encoders.info.input_size
        # A resize is worth a thread hop; flows already at the model's size only need a cast.
        prepared = await asyncio.to_thread(prepare_flow, flows, size) if needs_resize(flows, size) else prepare_flow(flows, size)
        return await self.flow_encoder.run(prepared)

    async def score(self, query: RewardQuery) -> dict[str, np.ndarray]:
        """similarity (N,) and, when asked for, z_flow, z_music, h_flow, h_music (N, D). Admitted
        (or refused with 503) before any work."""
        with self.admission.admit(query.n):
            if query.windows is not None:
                (h_flow, z_flow), (h_music, z_music) = await asyncio.gather(self._motion(query), self.music_encoder.run(query.windows))
            else:
                h_music, z_music = await self._track_rows(query)
                h_flow, z_flow = await self._motion(query)
        try:
            reply = {"similarity": similarity(z_flow, z_music)}
        except ScoreError as exc:
            raise ApiError(exc.status, str(exc)) from None
        if query.return_embeddings:
            reply.update(z_flow=z_flow, z_music=z_music, h_flow=h_flow, h_music=h_music)
        return reply

    async def register_track(self, audio: bytes, filename: str) -> Track:
        """Features of the audio and the music encoder over every frame, cached by content hash
        (and kept in the track store when there is one)."""
        name = safe_filename(filename)
        tid = track_id(audio, name)
        cached = await self.track(tid)
        if cached is not None:
            return cached
        if self._registering >= self.settings.track_slots:
            self._metrics.rejected.labels("tracks").inc()
            raise QueueFull(f"{self._registering} tracks are being registered (track_slots {self.settings.track_slots})")
        self._registering += 1
        try:
            samples, rate = await asyncio.to_thread(decode_audio, audio, name, self.settings.max_track_seconds)
            music = await asyncio.to_thread(_features, samples, rate, name)
            parts = []
            # One max_batch chunk at a time, so per-step requests interleave with a long track.
            for chunk in track_windows(music.features, self.encoders.info.window, self.settings.max_batch):
                parts.append(await self.music_encoder.run(chunk))
        finally:
            self._registering -= 1
        h = np.concatenate([p[0] for p in parts])
        z = np.concatenate([p[1] for p in parts])
        track = Track(track_id=tid, filename=name, music=music, h=h, z=z)
        self.tracks.put(track)
        self._count_cache()
        if self.store is not None:
            try:
                await asyncio.to_thread(self._keep, track)
            except OSError as exc:  # the track is still served from memory
                log.warning("could not store track %s in %s: %s", tid, self.store.location, exc)
        return track


def _features(samples: np.ndarray, rate: int, name: str) -> MusicFeatures:
    """dance.music features of decoded upload samples, with the tempo prior of the file's name, as
    dance.music gives them for the file itself; 422 for audio it refuses. Its feature cache goes to
    a folder dropped afterwards: the service keeps tracks itself, bounded."""
    with tempfile.TemporaryDirectory(prefix="flowdance-track-") as folder:
        try:
            music = music_features(samples, sr=rate, bpm=tempo_prior(name), cache_dir=folder)
        except MusicError as exc:
            raise ApiError(422, f"cannot read the uploaded audio {name!r}: {str(exc).removeprefix('audio array: ')}") from None
    music.source = name
    return music
