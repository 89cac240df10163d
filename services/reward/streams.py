"""Frame streams: the last frame of each env's stream, so a step sends each frame once.

A stream is named by its client (one per env). The store holds the last frame of each, bounded by
count and bytes (least recently used dropped) and by age (streams unused for ``ttl_s`` expire).
A stream it does not hold is reported, never guessed: the client resends that step with the
stream's previous frame, which also covers a restarted service or a restarted client.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass

import numpy as np

MAX_STREAM_ID_CHARS = 64


class UnknownStreams(LookupError):
    """Rows whose stream has no last frame here (new, expired, evicted, or the service restarted),
    or one of another size than the new frame: ``resized`` maps those to the (H, W, 3) held."""

    def __init__(self, stream_ids: list[str], resized: dict[str, tuple[int, ...]] | None = None) -> None:
        super().__init__(", ".join(stream_ids))
        self.stream_ids = stream_ids
        self.resized = resized or {}


@dataclass
class _Stream:
    frame: np.ndarray
    used: float


class StreamStore:
    """The last frame (uint8 (H, W, 3)) of at most ``capacity`` streams and ``max_bytes`` of frames,
    each kept ``ttl_s`` after its last use. Used from the event loop only, so it needs no lock."""

    def __init__(self, capacity: int, max_bytes: int, ttl_s: float) -> None:
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.ttl_s = ttl_s
        self.nbytes = 0
        self._streams: collections.OrderedDict[str, _Stream] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._streams)

    def previous(self, stream_ids: list[str], frames: np.ndarray, explicit: dict[int, np.ndarray]) -> np.ndarray:
        """(N, H, W, 3) uint8: the frame before ``frames[i]`` of each stream, ``explicit[i]`` where
        given, else the stream's last frame. UnknownStreams lists every stream that has neither;
        nothing changes then."""
        self._expire(time.monotonic())
        missing = [sid for i, sid in enumerate(stream_ids) if i not in explicit and (sid not in self._streams or self._streams[sid].frame.shape != frames.shape[1:])]
        if missing:
            raise UnknownStreams(missing, {sid: self._streams[sid].frame.shape for sid in missing if sid in self._streams})
        return np.stack([explicit[i] if i in explicit else self._streams[sid].frame for i, sid in enumerate(stream_ids)])

    def advance(self, stream_ids: list[str], frames: np.ndarray) -> None:
        """Each stream's last frame becomes ``frames[i]`` (copied: the request's buffer is not kept)."""
        now = time.monotonic()
        for sid, frame in zip(stream_ids, frames):
            old = self._streams.pop(sid, None)
            if old is not None:
                self.nbytes -= old.frame.nbytes
            self._streams[sid] = _Stream(frame.copy(), now)
            self.nbytes += frame.nbytes
        while self._streams and (len(self._streams) > self.capacity or self.nbytes > self.max_bytes):
            self._drop_oldest()

    def close(self, stream_id: str) -> bool:
        """Forgets a stream; False when it was not held."""
        old = self._streams.pop(stream_id, None)
        if old is not None:
            self.nbytes -= old.frame.nbytes
        return old is not None

    def _expire(self, now: float) -> None:
        # Least recently used first, so the expired ones are at the front.
        while self._streams and now - next(iter(self._streams.values())).used > self.ttl_s:
            self._drop_oldest()

    def _drop_oldest(self) -> None:
        _, dropped = self._streams.popitem(last=False)
        self.nbytes -= dropped.frame.nbytes
