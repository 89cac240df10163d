"""HTTP clients of the reward and flow services: keep-alive, timeouts, retries, protobuf by default.

    with RewardClient("http://127.0.0.1:8000") as client:
        client.wait_ready()
        track = client.register_track("music/mBR0.wav")
        music_obs = client.track_embeddings(track.track_id)          # (T, 512) h^m per frame
        result = client.reward(frames=pairs, track_ids=[track.track_id] * n, track_frames=t)
        result.similarity                                             # (n,) float32
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from google.protobuf.message import Message

from flowdance_client import codec
from flowdance_client.api import RewardModelInfo, RewardResult, ServiceError, ServiceUnavailable, TrackInfo
from flowdance_client.proto import common_pb2, flow_pb2, reward_pb2

PROTOCOLS = {"protobuf": codec.PROTOBUF, "json": codec.JSON}
# Failures worth another try: the server restarting or killed mid-request, a dropped keep-alive
# socket, an answer that took too long. Every call of these clients is idempotent (scores are
# pure functions, tracks are named by content), so a retried request does no harm.
RETRYABLE_ERRORS = (httpx.TransportError,)
# Busy (503), or a proxy or the reward service telling that what is behind it is down (502, 504).
RETRYABLE_STATUSES = (502, 503, 504)
# A 500 that the service did not write (its own errors are flowdance.Error in protobuf or JSON) is
# a proxy's: Ray Serve's proxy answers 500 in plain text when the replica serving the request died
# mid-request. Retried; the service's own 500 (a bug) is not, as it would fail again.
PROXY_FAILURE_STATUS = 500
BACKOFF_START_S = 0.1
BACKOFF_MAX_S = 5.0
# Longer than a service takes to restart (10-15 s with a model to load), so a restart is ridden out.
RETRY_DEADLINE_S = 60.0
READY_POLL_S = 0.25
# Sent with every request: should the service refuse it, its 503 carries a ticket, which the retry
# sends back so that the service lets refused clients in in the order it refused them.
TICKET_HEADER = "Retry-Ticket"
TICKET_ASK = "ask"


def retry_after_seconds(headers: Mapping[str, str]) -> float | None:
    """The pause a refusal's headers ask for (names lower-cased): ``Retry-After-Ms`` when present (a
    busy service's estimate of when its queue drains, finer than whole seconds), else
    ``Retry-After`` in seconds; at most BACKOFF_MAX_S; None when neither is a number."""
    for name, scale in (("retry-after-ms", 1e-3), ("retry-after", 1.0)):
        try:
            seconds = float(headers[name]) * scale
        except (KeyError, ValueError):
            continue
        if seconds == seconds:  # not NaN
            return min(max(seconds, 0.0), BACKOFF_MAX_S)
    return None


def spread_retry_after(seconds: float) -> float:
    """The pause before retrying after a server said ``Retry-After: seconds``: up to 50 % more, so
    that the clients it told the same at once do not all come back at once."""
    return seconds * random.uniform(1.0, 1.5)


def backoff_s(attempt: int) -> float:
    """The pause before try ``attempt + 1`` when the server said nothing of when to come back:
    jittered and doubling from BACKOFF_START_S up to BACKOFF_MAX_S."""
    return random.uniform(0.5, 1.0) * min(BACKOFF_START_S * 2 ** (attempt - 1), BACKOFF_MAX_S)


class _ServiceClient:
    service = "service"
    start_hint = ""
    # A cheap GET that needs the API key, to check it in wait_ready.
    key_check_path = "/metrics"

    def __init__(
        self, url: str, api_key: str | None = None, timeout: float = 30.0, retries: int | None = None,
        protocol: str = "protobuf", retry_deadline_s: float = RETRY_DEADLINE_S,
    ) -> None:
        """``retries``: most extra tries of one call (None: as many as fit); ``retry_deadline_s``:
        no new try starts later than this after the first (0: never retry)."""
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.retries = retries
        self.retry_deadline_s = retry_deadline_s
        self.media = PROTOCOLS[protocol]
        headers = {"Accept": self.media}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Blocks until GET /readyz answers 200; ServiceUnavailable after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        last = "no answer yet"
        while True:
            try:
                response = self._http.get("/readyz")
            except httpx.TransportError as exc:
                last = f"unreachable ({type(exc).__name__}: {exc})"
            else:
                if response.status_code == 200:
                    self._check_key()
                    return
                if response.status_code == 401:
                    raise ServiceError(f"{self.service} at {self.url}: {self._error_message(response)}", 401)
                health = self._body(response, common_pb2.Health)
                last = f"not ready (HTTP {response.status_code}: {health.get('status', '')} {health.get('detail', '')})"
            if time.monotonic() >= deadline:
                raise ServiceUnavailable(f"{self.service} at {self.url} is {last} after {timeout:g} s; {self.start_hint}")
            time.sleep(READY_POLL_S)

    def _check_key(self) -> None:
        """ServiceError 401 now, not at the first call, when the API key is missing or wrong: the
        readiness probe answers without one (the services' open_probes)."""
        response = self._http.get(self.key_check_path)
        if response.status_code == 401:
            raise ServiceError(f"{self.service} at {self.url}: {self._error_message(response)}", 401)

    @staticmethod
    def _body(response: httpx.Response, message_cls: type[Message]) -> dict[str, Any]:
        media = codec.media_type(response.headers.get("content-type")) or codec.JSON
        try:
            return codec.decode(response.content, message_cls, media)
        except codec.WireFormatError:
            # Not one of ours (e.g. a proxy's error page): keep its text.
            return {"message": response.text[:200], "status": response.text[:200]}

    def _error_message(self, response: httpx.Response) -> str:
        return self._body(response, common_pb2.Error).get("message", "")

    def _call(self, method: str, path: str, *, content: bytes | None = None, content_type: str | None = None, params: dict[str, Any] | None = None,
              content_after_drop: Callable[[], bytes] | None = None) -> httpx.Response:
        """One request, retried on RETRYABLE_ERRORS and RETRYABLE_STATUSES with jittered exponential
        backoff (or the server's Retry-After) until ``retries`` or ``retry_deadline_s`` runs out. A
        refusal's ticket is sent back with the retry, after exactly the wait it asked for: the
        service holds the room for it then, so the spread that keeps clients without tickets from
        coming back together would only leave that room idle. ``content_after_drop``: the body of
        the tries after a transport error, for a request whose repeat must differ once the server
        may have taken it unanswered (a frame stream's step)."""
        headers = {TICKET_HEADER: TICKET_ASK}
        if content_type:
            headers["Content-Type"] = content_type
        started = time.monotonic()
        attempt = 0
        while True:
            try:
                response = self._http.request(method, path, content=content, headers=headers, params=params)
            except RETRYABLE_ERRORS as exc:
                failure, wait, ticket = f"unreachable ({type(exc).__name__}: {exc})", None, None
                cause: Exception | None = exc
                if content_after_drop is not None:
                    content, content_after_drop = content_after_drop(), None
            else:
                if response.status_code == 200:
                    return response
                if response.status_code not in RETRYABLE_STATUSES and not self._proxy_failure(response):
                    raise ServiceError(f"{self.service} {method} {path}: HTTP {response.status_code}: {self._error_message(response)}", response.status_code)
                failure, wait, cause = f"HTTP {response.status_code}: {self._error_message(response)}", self._retry_after(response), None
                ticket = response.headers.get(TICKET_HEADER)
                if ticket:
                    headers[TICKET_HEADER] = ticket
            attempt += 1
            if wait is None:
                delay = backoff_s(attempt)
            else:
                delay = wait if ticket else spread_retry_after(wait)
            status = None if cause is not None else response.status_code
            cls = ServiceUnavailable if status in (None, PROXY_FAILURE_STATUS, *RETRYABLE_STATUSES) else ServiceError
            self._pause_before_retry(started, attempt, delay, cause, lambda message: cls(message, status), f"{self.url}: {method} {path} {failure}")

    def _pause_before_retry(self, started: float, attempt: int, delay: float, cause: Exception | None,
                            give_up: Callable[[str], ServiceError], failure: str) -> None:
        """Sleeps ``delay`` s (at most until ``retry_deadline_s``) before try ``attempt + 1``; raises
        ``give_up(message)`` from ``cause`` once ``retries`` or the deadline has run out, the message
        naming ``failure`` (where it happened and what), the tries and the time they took."""
        elapsed = time.monotonic() - started
        if (self.retries is not None and attempt > self.retries) or elapsed >= self.retry_deadline_s:
            hint = f"; {self.start_hint}" if cause is not None else ""
            raise give_up(f"{self.service} at {failure} after {attempt} tries in {elapsed:.1f} s{hint}") from cause
        time.sleep(min(delay, self.retry_deadline_s - elapsed))

    @staticmethod
    def _proxy_failure(response: httpx.Response) -> bool:
        """A 500 from a proxy in front of the service (see PROXY_FAILURE_STATUS), not from the service."""
        return response.status_code == PROXY_FAILURE_STATUS and codec.media_type(response.headers.get("content-type")) not in codec.MEDIA_TYPES

    @staticmethod
    def _retry_after(response: httpx.Response) -> float | None:
        return retry_after_seconds(response.headers)

    def _post(self, path: str, values: dict[str, Any], request_cls: type[Message], reply_cls: type[Message],
              values_after_drop: dict[str, Any] | None = None) -> dict[str, Any]:
        after_drop = (lambda: codec.encode(values_after_drop, request_cls, self.media)) if values_after_drop is not None else None
        response = self._call("POST", path, content=codec.encode(values, request_cls, self.media), content_type=self.media, content_after_drop=after_drop)
        return self._decode(response, reply_cls)

    def _decode(self, response: httpx.Response, reply_cls: type[Message]) -> dict[str, Any]:
        media = codec.media_type(response.headers.get("content-type")) or self.media
        return codec.decode(response.content, reply_cls, media)


def _track_info(values: dict[str, Any]) -> TrackInfo:
    return TrackInfo(
        track_id=values["track_id"],
        frames=int(values.get("frames", 0)),
        bpm=float(values.get("bpm", 0.0)),
        beats=np.asarray(values.get("beats", []), dtype=np.int64),
        fps=float(values.get("fps", 0.0)),
        peaks=np.asarray(values.get("peaks", []), dtype=np.int64),
        filename=values.get("filename", ""),
    )


def _music_values(windows: np.ndarray | None, track_ids: list[str] | None, track_frames: np.ndarray | list[int] | None) -> dict[str, Any]:
    """The music fields of a request, those given: windows, or track_ids + track_frames."""
    values: dict[str, Any] = {}
    if windows is not None:
        values["windows"] = np.asarray(windows, dtype=np.float32)
    if track_ids is not None:
        values["track_ids"] = list(track_ids)
    if track_frames is not None:
        values["track_frames"] = np.asarray(track_frames, dtype=np.int64)
    return values


class RewardClient(_ServiceClient):
    """Client of ``python -m services.reward``; one ``reward`` call per vectorised env step."""

    service = "reward service"
    start_hint = "start it with: python -m services.reward --model-dir <folder with the .onnx files>"
    key_check_path = "/model"

    def __init__(
        self, url: str = "http://127.0.0.1:8000", api_key: str | None = None, timeout: float = 30.0, retries: int | None = None,
        protocol: str = "protobuf", retry_deadline_s: float = RETRY_DEADLINE_S,
    ) -> None:
        super().__init__(url, api_key, timeout, retries, protocol, retry_deadline_s)
        # What this client registered, so that a service that lost its tracks (restarted without
        # a track store) gets them again instead of failing the caller with 404.
        self._uploads: dict[str, dict[str, Any]] = {}

    def model_info(self) -> RewardModelInfo:
        """Which export the service runs (GET /model)."""
        return RewardModelInfo.from_values(self._decode(self._call("GET", "/model"), reward_pb2.ModelInfo))

    def register_track(self, path: str | Path) -> TrackInfo:
        """Uploads an audio file; the server computes its features and music embeddings once."""
        path = Path(path)
        values = {"audio": path.read_bytes(), "filename": path.name}
        info = _track_info(self._post("/tracks", values, reward_pb2.TrackUpload, reward_pb2.TrackInfo))
        self._uploads[info.track_id] = values
        return info

    def _reregister(self, exc: ServiceError, track_ids: list[str]) -> None:
        """After a 404 "unknown track_id": upload again what this client registered (the same
        audio gives the same id); re-raises ``exc`` when it holds none of ``track_ids``."""
        known = [tid for tid in dict.fromkeys(track_ids) if tid in self._uploads]
        if exc.status != 404 or "unknown track_id" not in str(exc) or not known:
            raise exc
        for tid in known:
            again = self._post("/tracks", self._uploads[tid], reward_pb2.TrackUpload, reward_pb2.TrackInfo)
            if again["track_id"] != tid:
                raise ServiceError(f"{self.service} at {self.url} gave the re-registered audio of track {tid} the id {again['track_id']}: it runs another feature version or tempo rule", 409)

    def _track_call(self, track_ids: list[str], call):
        try:
            return call()
        except ServiceError as exc:
            self._reregister(exc, track_ids)
        return call()

    def track_info(self, track_id: str) -> TrackInfo:
        response = self._track_call([track_id], lambda: self._call("GET", f"/tracks/{track_id}"))
        return _track_info(self._decode(response, reward_pb2.TrackInfo))

    def track_embeddings(self, track_id: str) -> np.ndarray:
        """(T, 512) float32 h^m of every frame of a registered track (the policy's music observation)."""
        response = self._track_call([track_id], lambda: self._call("GET", f"/tracks/{track_id}", params={"embeddings": "true"}))
        return self._decode(response, reward_pb2.TrackInfo)["embeddings"].astype(np.float32, copy=False)

    def reward(
        self,
        *,
        frames: np.ndarray | None = None,
        flows: np.ndarray | None = None,
        windows: np.ndarray | None = None,
        track_ids: list[str] | None = None,
        track_frames: np.ndarray | list[int] | None = None,
        return_embeddings: bool = False,
    ) -> RewardResult:
        """Scores N steps. Motion: ``frames`` uint8 (N, 2, H, W, 3) (previous, current) or ``flows``
        float32 (N, 2, H, W). Music: ``windows`` (N, 2w+1, 35) or ``track_ids`` (N) with
        ``track_frames`` (N,)."""
        values = reward_values(frames, flows, windows, track_ids, track_frames, return_embeddings)
        reply = self._track_call(list(track_ids or []), lambda: self._post("/reward", values, reward_pb2.RewardRequest, reward_pb2.RewardResponse))
        return reward_result(reply)

    def stream_step(
        self,
        stream_ids: list[str],
        frames: np.ndarray,
        *,
        previous: np.ndarray | None = None,
        previous_rows: list[int] | None = None,
        windows: np.ndarray | None = None,
        track_ids: list[str] | None = None,
        track_frames: np.ndarray | list[int] | None = None,
        every_previous: np.ndarray | None = None,
    ) -> RewardResult:
        """One step of N frame streams (POST /streams): ``frames`` uint8 (N, H, W, 3), the new frame
        of each of ``stream_ids``; ``previous`` (M, H, W, 3) the frames before it for the rows
        ``previous_rows``, where the service may not hold them. Music as for `reward`. A stream the
        service does not hold raises ServiceError 409; `flowdance_client.streams.FrameStreams`
        handles that (and the bookkeeping). ``every_previous``: each stream's frame before
        ``frames`` (N, H, W, 3), sent with a try after a dropped connection, since the service may
        have taken the step, and kept its frames, before the answer was lost."""
        values = stream_values(stream_ids, frames, previous, previous_rows, windows, track_ids, track_frames)
        after_drop = None
        if every_previous is not None:
            after_drop = stream_values(stream_ids, frames, every_previous, list(range(len(stream_ids))), windows, track_ids, track_frames)
        reply = self._track_call(list(track_ids or []), lambda: self._post("/streams", values, reward_pb2.StreamRequest, reward_pb2.RewardResponse, after_drop))
        return RewardResult(similarity=reply["similarity"])

    def auth_headers(self) -> dict[str, str]:
        """The Authorization header this client sends, if it has an API key."""
        key = self._http.headers.get("Authorization")
        return {"Authorization": key} if key else {}


def reward_values(
    frames: np.ndarray | None, flows: np.ndarray | None, windows: np.ndarray | None, track_ids: list[str] | None,
    track_frames: np.ndarray | list[int] | None, return_embeddings: bool,
) -> dict[str, Any]:
    """The fields of a RewardRequest (see `RewardClient.reward`)."""
    values: dict[str, Any] = {"return_embeddings": return_embeddings}
    if frames is not None:
        frames = np.asarray(frames)
        if frames.ndim != 5 or frames.shape[1] != 2:
            raise ValueError(f"frames must be (N, 2, H, W, 3), got shape {frames.shape}")
        values["frames_a"] = np.ascontiguousarray(frames[:, 0])
        values["frames_b"] = np.ascontiguousarray(frames[:, 1])
    if flows is not None:
        values["flows"] = np.asarray(flows, dtype=np.float32)
    values.update(_music_values(windows, track_ids, track_frames))
    return values


def reward_result(reply: dict[str, Any]) -> RewardResult:
    """A decoded RewardResponse as the clients return it."""
    return RewardResult(**{name: reply.get(name) for name in ("similarity", "z_flow", "z_music", "h_flow", "h_music")})


def stream_values(
    stream_ids: list[str], frames: np.ndarray, previous: np.ndarray | None, previous_rows: list[int] | None,
    windows: np.ndarray | None, track_ids: list[str] | None, track_frames: np.ndarray | list[int] | None,
) -> dict[str, Any]:
    """The fields of a StreamRequest (see `RewardClient.stream_step`)."""
    values: dict[str, Any] = {"stream_ids": list(stream_ids), "frames": np.ascontiguousarray(frames, dtype=np.uint8)}
    if previous is not None and len(previous):
        values["previous"] = np.ascontiguousarray(previous, dtype=np.uint8)
        values["previous_rows"] = np.asarray(previous_rows, dtype=np.int64)
    values.update(_music_values(windows, track_ids, track_frames))
    return values


class FlowClient(_ServiceClient):
    """Client of ``python -m services.flow``."""

    service = "flow service"
    start_hint = "start it with: python -m services.flow"

    def __init__(
        self, url: str = "http://127.0.0.1:8001", api_key: str | None = None, timeout: float = 30.0, retries: int | None = None,
        protocol: str = "protobuf", retry_deadline_s: float = RETRY_DEADLINE_S,
    ) -> None:
        super().__init__(url, api_key, timeout, retries, protocol, retry_deadline_s)

    def flow(self, frames_a: np.ndarray, frames_b: np.ndarray, dtype: str = "float32") -> np.ndarray:
        """uint8 (N, H, W, 3) RGB pairs -> (N, 2, H, W) flow in pixels per frame, as ``dtype``."""
        values = {"frames_a": np.asarray(frames_a), "frames_b": np.asarray(frames_b), "dtype": dtype}
        return self._post("/flow", values, flow_pb2.FlowRequest, flow_pb2.FlowResponse)["flow"]
