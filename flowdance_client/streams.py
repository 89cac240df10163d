"""Frame streams: a vectorised env's frames sent once each, not as pairs.

    streams = FrameStreams(client, n_envs)
    streams.start(range(n_envs), first_frames)           # after reset: where each stream starts
    result = streams.reward(frames, track_ids=..., track_frames=...)   # each step
    streams.start([i], reset_frame)                      # env i began a new episode
    streams.close()

The reward service keeps each stream's last frame and scores (last frame, new frame). This object
keeps a copy too, so whenever the service does not hold a stream's last frame (its first step, a
new episode, or a service that restarted or forgot it: answered 409) it sends that frame along,
and the caller never sees the difference from frame pairs.

The steps go over one WebSocket (the service's ``/streams/ws``, `StreamSocket`): a message each
way instead of an HTTP request, which costs both ends less CPU per step (bench.env_steps). A service
or proxy without that endpoint gets POST /streams instead (``transport="auto"``).
"""

from __future__ import annotations

import json
import time
import uuid
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from flowdance_client import codec
from flowdance_client.api import RewardResult, ServiceError, ServiceUnavailable
from flowdance_client.clients import RewardClient, backoff_s, spread_retry_after, stream_values
from flowdance_client.proto import reward_pb2

SOCKET_PATH = "/streams/ws"
TRANSPORTS = ("auto", "websocket", "http")
# The handshake refusal that is not about the WebSocket: a missing or wrong API key.
UNAUTHORIZED = 401
# The close code of a message over the server's bound (RFC 6455).
MESSAGE_TOO_BIG = 1009
# Refusals worth another try: busy, or a proxy telling that what is behind it is down.
RETRYABLE_STATUSES = (502, 503, 504)


class NoStreamSocket(ServiceError):
    """The service (or a proxy in front of it) has no /streams/ws WebSocket."""


class StreamSocket:
    """`RewardClient.stream_step` over one WebSocket to the service's /streams/ws. It retries as
    the client does (``retries``, ``retry_deadline_s``): a dropped connection is opened again and
    the step sent again, a busy service's 503 is waited out as its ``retry_after_ms`` says. Not
    for several threads at once (the steps of one connection are answered in order)."""

    def __init__(self, client: RewardClient, open_timeout: float = 10.0) -> None:
        self.client = client
        scheme, rest = client.url.split("://", 1)
        self.url = f"{'wss' if scheme == 'https' else 'ws'}://{rest}{SOCKET_PATH}"
        self.open_timeout = open_timeout
        self.reconnects = 0
        self._socket: ClientConnection | None = None
        self._opened = False

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None

    def step(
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
        """As `RewardClient.stream_step`. ``every_previous``: each stream's frame before ``frames``
        (N, H, W, 3); sent with a step that is retried on a new connection, since the service may
        have taken the step and kept its frames before the connection dropped."""
        media = self.client.media

        def body(after_drop: bool) -> bytes:
            if after_drop and every_previous is not None:
                values = stream_values(stream_ids, frames, every_previous, list(range(len(stream_ids))), windows, track_ids, track_frames)
            else:
                values = stream_values(stream_ids, frames, previous, previous_rows, windows, track_ids, track_frames)
            return codec.encode(values, reward_pb2.StreamRequest, media)

        reply = self.client._track_call(list(track_ids or []), lambda: self._exchange(body))
        return RewardResult(similarity=reply["similarity"])

    def _connect(self) -> ClientConnection:
        try:
            socket = connect(self.url, additional_headers=self.client.auth_headers(), compression=None, open_timeout=self.open_timeout, max_size=None)
        except InvalidStatus as exc:
            status = exc.response.status_code
            detail = exc.response.body.decode(errors="replace")[:200] if exc.response.body else ""
            message = f"{self.client.service} at {self.url}: WebSocket refused with HTTP {status} {detail}".rstrip()
            if status != UNAUTHORIZED and not self._opened:
                # Never opened: no such endpoint (an older service answers 403) or a proxy in front
                # that does not pass WebSockets on (400, 404, 426, 502, ...).
                raise NoStreamSocket(message, status) from None
            raise ServiceError(message, status) from None
        if self._opened:
            self.reconnects += 1
        self._opened = True
        return socket

    def _exchange(self, body: Callable[[bool], bytes]) -> dict[str, Any]:
        started = time.monotonic()
        attempt = 0
        dropped = False
        while True:
            cause: Exception | None = None
            try:
                if self._socket is None:
                    self._socket = self._connect()
                message = body(dropped)
                self._socket.send(message if self.client.media == codec.PROTOBUF else message.decode())
                answer = self._socket.recv(timeout=self.client.timeout)
            except ServiceError as exc:
                if exc.status not in RETRYABLE_STATUSES:
                    raise
                failure, wait = str(exc), None
            except (ConnectionClosed, InvalidHandshake, OSError, TimeoutError) as exc:
                self.close()
                if isinstance(exc, ConnectionClosed) and exc.rcvd is not None and exc.rcvd.code == MESSAGE_TOO_BIG:
                    raise ServiceError(f"{self.client.service} at {self.url}: a step of {len(message)} bytes is over the service's limit "
                                       "(its --max-body-bytes): send fewer or smaller frames per step", 413) from None
                # Closed, refused, reset, or no answer in time: a new connection, and the step again.
                dropped = True
                failure, wait, cause = f"unreachable ({type(exc).__name__}: {exc})", None, exc
            else:
                if isinstance(answer, bytes):
                    return codec.decode(answer, reward_pb2.RewardResponse, codec.PROTOBUF)
                error = _error_of(answer)
                if error is None:
                    return codec.decode(answer.encode(), reward_pb2.RewardResponse, codec.JSON)
                status, text = int(error.get("status", 500)), str(error.get("message", ""))
                if status not in RETRYABLE_STATUSES:
                    raise ServiceError(f"{self.client.service} {SOCKET_PATH}: {status}: {text}", status)
                failure = f"{status}: {text}"
                wait = float(error["retry_after_ms"]) / 1000 if isinstance(error.get("retry_after_ms"), (int, float)) else None
            attempt += 1
            delay = backoff_s(attempt) if wait is None else spread_retry_after(wait)
            self.client._pause_before_retry(started, attempt, delay, cause, ServiceUnavailable, f"{self.url}: {failure}")


def _error_of(text: str) -> dict[str, Any] | None:
    """The error object of a text answer, None when it is a JSON RewardResponse."""
    try:
        parsed = json.loads(text)
    except ValueError:
        return {"status": 502, "message": f"not an answer of the reward service: {text[:200]!r}"}
    error = parsed.get("error") if isinstance(parsed, dict) else None
    return error if isinstance(error, dict) else None


class FrameStreams:
    """``n`` frame streams on the service behind ``client``, one per env, named ``<prefix>-<i>``
    (a fresh random prefix unless given, so two trainers never share a stream). ``transport``:
    ``websocket`` (/streams/ws), ``http`` (POST /streams), or ``auto``: the WebSocket, else HTTP
    where the service or a proxy has no WebSocket endpoint."""

    def __init__(self, client: RewardClient, n: int, prefix: str | None = None, transport: str = "auto") -> None:
        if n < 1:
            raise ValueError(f"need at least one stream, got n={n}")
        if transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
        self.transport = transport
        self.socket: StreamSocket | None = None
        self.client = client
        self.ids = [f"{prefix or uuid.uuid4().hex[:16]}-{i}" for i in range(n)]
        self._last: np.ndarray | None = None
        # Rows whose previous frame the service may not hold, so the next step sends it.
        self._unsent: set[int] = set(range(n))
        self.resent_steps = 0

    @property
    def client(self) -> RewardClient:
        return self._client

    @client.setter
    def client(self, client: RewardClient) -> None:
        """Another client (e.g. of a service moved elsewhere): the streams go on there."""
        self.close()
        self._client = client
        self.socket = StreamSocket(client) if self.transport != "http" else None

    def close(self) -> None:
        if self.socket is not None:
            self.socket.close()

    def __enter__(self) -> FrameStreams:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def start(self, rows: Iterable[int], frames: np.ndarray) -> None:
        """Streams ``rows`` continue from ``frames`` (uint8 (len(rows), H, W, 3)), e.g. the first
        frames of new episodes; sent with the next step."""
        rows = list(rows)
        frames = np.asarray(frames, dtype=np.uint8)
        if self._last is None or self._last.shape[1:] != frames.shape[1:]:
            if sorted(rows) != list(range(len(self.ids))):
                raise ValueError("the first start() (or one with a new frame size) must give every stream's frame")
            self._last = np.empty((len(self.ids), *frames.shape[1:]), np.uint8)
        self._last[rows] = frames
        self._unsent.update(rows)

    def reward(self, frames: np.ndarray, **music: Any) -> RewardResult:
        """Scores each stream's (last frame, ``frames[i]``): uint8 (N, H, W, 3). ``music``:
        ``track_ids`` + ``track_frames``, or ``windows``, as for `RewardClient.reward`."""
        if self._last is None:
            raise RuntimeError("call start() with every stream's first frame before reward()")
        frames = np.ascontiguousarray(frames, dtype=np.uint8)
        if frames.shape != self._last.shape:
            raise ValueError(f"frames must be {self._last.shape} (one per stream, as started), got {frames.shape}")
        try:
            result = self._step(frames, sorted(self._unsent), music)
        except ServiceError as exc:
            if exc.status != 409 or "unknown stream" not in str(exc):
                raise
            # The service lost (or never had) some streams: resend the step with every previous frame.
            self.resent_steps += 1
            result = self._step(frames, list(range(len(self.ids))), music)
        self._last = frames.copy()
        self._unsent.clear()
        return result

    def _step(self, frames: np.ndarray, rows: list[int], music: dict[str, Any]) -> RewardResult:
        previous = self._last[rows] if rows else None
        if self.socket is not None:
            try:
                return self.socket.step(self.ids, frames, previous=previous, previous_rows=rows, every_previous=self._last, **music)
            except NoStreamSocket as exc:
                if self.transport == "websocket":
                    raise
                warnings.warn(f"{exc}; sending frame streams over POST /streams instead", RuntimeWarning, stacklevel=3)
                self.socket = None
        return self.client.stream_step(self.ids, frames, previous=previous, previous_rows=rows, every_previous=self._last, **music)
