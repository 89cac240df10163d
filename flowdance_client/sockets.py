"""The reward service's endpoints over one WebSocket each: a message each way per call instead of
an HTTP request, which costs both ends less CPU per call (bench.reward_load, bench.env_steps).

    with RewardClient(url) as client, RewardSocket(client) as socket:
        result = socket.reward(flows=flows, track_ids=ids, track_frames=t)   # as client.reward

`RewardSocket` is POST /reward over /reward/ws; `flowdance_client.streams.StreamSocket` is POST
/streams over /streams/ws. Both retry as `RewardClient` does, and where the service or a proxy in
front of it has no such WebSocket, ``transport="auto"`` goes on over HTTP.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from google.protobuf.message import Message
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from flowdance_client import codec
from flowdance_client.api import RewardResult, ServiceError, ServiceUnavailable
from flowdance_client.clients import RewardClient, backoff_s, reward_result, reward_values, spread_retry_after
from flowdance_client.proto import reward_pb2

TRANSPORTS = ("auto", "websocket", "http")
# The handshake refusal that is not about the WebSocket: a missing or wrong API key.
UNAUTHORIZED = 401
# The close code of a message over the server's bound (RFC 6455).
MESSAGE_TOO_BIG = 1009
# Refusals worth another try: busy, or a proxy telling that what is behind it is down.
RETRYABLE_STATUSES = (502, 503, 504)


class NoSocketEndpoint(ServiceError):
    """The service (or a proxy in front of it) has no such WebSocket endpoint."""


class ServiceSocket:
    """One WebSocket to the endpoint ``path`` of the service behind ``client``, opened at the first
    call. It retries as the client does (``retries``, ``retry_deadline_s``): a dropped connection
    is opened again and the call sent again, a busy service's 503 is waited out as its
    ``retry_after_ms`` says. Not for several threads at once (the calls of one connection are
    answered in order)."""

    def __init__(self, client: RewardClient, path: str, open_timeout: float = 10.0) -> None:
        self.client = client
        self.path = path
        scheme, rest = client.url.split("://", 1)
        self.url = f"{'wss' if scheme == 'https' else 'ws'}://{rest}{path}"
        self.open_timeout = open_timeout
        self.reconnects = 0
        self._socket: ClientConnection | None = None
        self._opened = False

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None

    def __enter__(self):
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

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
                raise NoSocketEndpoint(message, status) from None
            raise ServiceError(message, status) from None
        if self._opened:
            self.reconnects += 1
        self._opened = True
        return socket

    def exchange(self, body: Callable[[bool], bytes], reply_cls: type[Message]) -> dict[str, Any]:
        """Sends ``body(after_drop)`` (the encoded request; ``after_drop`` is True for a try after
        a dropped connection) and answers the decoded ``reply_cls``; ServiceError for a refusal."""
        started = time.monotonic()
        attempt = 0
        dropped = False
        while True:
            cause: Exception | None = None
            status: int | None = None
            try:
                if self._socket is None:
                    self._socket = self._connect()
                message = body(dropped)
                self._socket.send(message if self.client.media == codec.PROTOBUF else message.decode())
                answer = self._socket.recv(timeout=self.client.timeout)
            except ServiceError as exc:
                if exc.status not in RETRYABLE_STATUSES:
                    raise
                failure, wait, status = str(exc), None, exc.status
            except (ConnectionClosed, InvalidHandshake, OSError, TimeoutError) as exc:
                self.close()
                if isinstance(exc, ConnectionClosed) and exc.rcvd is not None and exc.rcvd.code == MESSAGE_TOO_BIG:
                    raise ServiceError(f"{self.client.service} at {self.url}: a call of {len(message)} bytes is over the service's limit "
                                       "(its --max-body-bytes): send fewer or smaller items per call", 413) from None
                # Closed, refused, reset, or no answer in time: a new connection, and the call again.
                dropped = True
                failure, wait, cause = f"unreachable ({type(exc).__name__}: {exc})", None, exc
            else:
                if isinstance(answer, bytes):
                    return codec.decode(answer, reply_cls, codec.PROTOBUF)
                error = _error_of(answer)
                if error is None:
                    return codec.decode(answer.encode(), reply_cls, codec.JSON)
                status, text = int(error.get("status", 500)), str(error.get("message", ""))
                if status not in RETRYABLE_STATUSES:
                    raise ServiceError(f"{self.client.service} {self.path}: {status}: {text}", status)
                failure = f"{status}: {text}"
                wait = float(error["retry_after_ms"]) / 1000 if isinstance(error.get("retry_after_ms"), (int, float)) else None
            attempt += 1
            delay = backoff_s(attempt) if wait is None else spread_retry_after(wait)
            self.client._pause_before_retry(started, attempt, delay, cause, lambda message, status=status: ServiceUnavailable(message, status), f"{self.url}: {failure}")


def _error_of(text: str) -> dict[str, Any] | None:
    """The error object of a text answer, None when it is a JSON reply."""
    try:
        parsed = json.loads(text)
    except ValueError:
        return {"status": 502, "message": f"not an answer of the reward service: {text[:200]!r}"}
    error = parsed.get("error") if isinstance(parsed, dict) else None
    return error if isinstance(error, dict) else None


class RewardSocket(ServiceSocket):
    """`RewardClient.reward` over one WebSocket to the service's /reward/ws, for a simulator that
    scores a step at a time. ``transport``: ``websocket``, ``http`` (POST /reward, as the client
    itself), or ``auto``: the WebSocket, else POST /reward where the service or a proxy has no
    WebSocket endpoint (with a RuntimeWarning saying so)."""

    SOCKET_PATH = "/reward/ws"

    def __init__(self, client: RewardClient, transport: str = "auto", open_timeout: float = 10.0) -> None:
        if transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
        super().__init__(client, self.SOCKET_PATH, open_timeout)
        self.transport = transport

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
        """As `RewardClient.reward`: ``frames`` uint8 (N, 2, H, W, 3) or ``flows`` float32 (N, 2,
        H, W); ``windows`` (N, 2w+1, 35) or ``track_ids`` (N) with ``track_frames`` (N,)."""
        if self.transport == "http":
            return self.client.reward(frames=frames, flows=flows, windows=windows, track_ids=track_ids, track_frames=track_frames,
                                      return_embeddings=return_embeddings)
        values = reward_values(frames, flows, windows, track_ids, track_frames, return_embeddings)
        encoded = codec.encode(values, reward_pb2.RewardRequest, self.client.media)
        try:
            reply = self.client._track_call(list(track_ids or []), lambda: self.exchange(lambda _after_drop: encoded, reward_pb2.RewardResponse))
        except NoSocketEndpoint as exc:
            if self.transport == "websocket":
                raise
            warnings.warn(f"{exc}; scoring over POST /reward instead", RuntimeWarning, stacklevel=2)
            self.transport = "http"
            return self.reward(frames=frames, flows=flows, windows=windows, track_ids=track_ids, track_frames=track_frames, return_embeddings=return_embeddings)
        return reward_result(reply)
