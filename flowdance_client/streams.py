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

import uuid
import warnings
from collections.abc import Iterable
from typing import Any

import numpy as np

from flowdance_client import codec
from flowdance_client.api import RewardResult, ServiceError
from flowdance_client.clients import RewardClient, stream_values
from flowdance_client.proto import reward_pb2
from flowdance_client.sockets import TRANSPORTS, NoSocketEndpoint, ServiceSocket

SOCKET_PATH = "/streams/ws"


class StreamSocket(ServiceSocket):
    """`RewardClient.stream_step` over one WebSocket to the service's /streams/ws
    (`flowdance_client.sockets.ServiceSocket`: retried as the client retries)."""

    def __init__(self, client: RewardClient, open_timeout: float = 10.0) -> None:
        super().__init__(client, SOCKET_PATH, open_timeout)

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

        reply = self.client._track_call(list(track_ids or []), lambda: self.exchange(body, reward_pb2.RewardResponse))
        return RewardResult(similarity=reply["similarity"])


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
            except NoSocketEndpoint as exc:
                if self.transport == "websocket":
                    raise
                warnings.warn(f"{exc}; sending frame streams over POST /streams instead", RuntimeWarning, stacklevel=3)
                self.socket = None
        return self.client.stream_step(self.ids, frames, previous=previous, previous_rows=rows, every_previous=self._last, **music)
