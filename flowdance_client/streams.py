"""Frame streams: a vectorised env's frames sent once each, not as pairs.

    streams = FrameStreams(client, n_envs)
    streams.start(range(n_envs), first_frames)           # after reset: where each stream starts
    result = streams.reward(frames, track_ids=..., track_frames=...)   # each step
    streams.start([i], reset_frame)                      # env i began a new episode

The reward service keeps each stream's last frame and scores (last frame, new frame). This object
keeps a copy too, so whenever the service does not hold a stream's last frame (its first step, a
new episode, or a service that restarted or forgot it: answered 409) it sends that frame along,
and the caller never sees the difference from frame pairs.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterable
from typing import Any

import numpy as np

from flowdance_client.api import RewardResult, ServiceError
from flowdance_client.clients import RewardClient


class FrameStreams:
    """``n`` frame streams on the service behind ``client``, one per env, named ``<prefix>-<i>``
    (a fresh random prefix unless given, so two trainers never share a stream)."""

    def __init__(self, client: RewardClient, n: int, prefix: str | None = None) -> None:
        if n < 1:
            raise ValueError(f"need at least one stream, got n={n}")
        self.client = client
        self.ids = [f"{prefix or uuid.uuid4().hex[:16]}-{i}" for i in range(n)]
        self._last: np.ndarray | None = None
        # Rows whose previous frame the service may not hold, so the next step sends it.
        self._unsent: set[int] = set(range(n))
        self.resent_steps = 0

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
        return self.client.stream_step(self.ids, frames, previous=previous, previous_rows=rows, **music)
