"""Registered tracks shared by every replica of the reward deployment: a `TrackBoard` deployment (one
replica, memory only, bounded like the memory cache) and `SharedTrackStore`, the reward service's
`TrackStorage` over a handle to it. A track registered on one replica is then found by all the
others, so a trainer never meets a 404 because the proxy picked another replica."""

from __future__ import annotations

import dataclasses
import logging

from ray import serve
from ray.exceptions import RayError
from ray.serve.handle import DeploymentHandle

from dance.reward.runtime import Track
from services.reward.tracks import TrackCache

log = logging.getLogger("flowdance.services.cluster")
# Seconds a replica waits for the board before it treats a track as absent (the caller then gets
# 404 and its client registers the track again, as after a restart without a track store).
BOARD_TIMEOUT_S = 10.0


def _key(fingerprint: str, track_id: str) -> str:
    # Embeddings belong to one export: replicas of another model (a rolling update) never see them.
    return f"{fingerprint}/{track_id}"


@serve.deployment(num_replicas=1, ray_actor_options={"num_cpus": 0}, max_ongoing_requests=1000)
class TrackBoard:
    """Tracks by model fingerprint and track id in one replica's memory: at most ``capacity``
    tracks and ``max_mb`` MiB of arrays, least recently used dropped. Lost when the replica
    restarts: clients register their tracks again on the 404."""

    def __init__(self, capacity: int, max_mb: float) -> None:
        self._tracks = TrackCache(capacity, int(max_mb * 2**20))

    def put(self, fingerprint: str, track: Track) -> tuple[int, int]:
        """Keep ``track``; answers the board's (tracks, bytes) after it."""
        self._tracks.put(dataclasses.replace(track, track_id=_key(fingerprint, track.track_id)))
        return self.usage()

    def get(self, fingerprint: str, track_id: str) -> Track | None:
        track = self._tracks.get(_key(fingerprint, track_id))
        return None if track is None else dataclasses.replace(track, track_id=track_id)

    def usage(self) -> tuple[int, int]:
        return len(self._tracks), self._tracks.nbytes


class SharedTrackStore:
    """The reward service's track store (services.reward.tracks.TrackStorage) on the `TrackBoard`
    behind ``board``, for the model ``fingerprint``. Blocking, like every TrackStorage: the service
    calls it from worker threads (a handle's ``result()`` must not run on an event loop)."""

    kind = "tracks_shared"

    def __init__(self, board: DeploymentHandle, fingerprint: str) -> None:
        self._board = board
        self._fingerprint = fingerprint
        self.location = f"the track board of deployment {board.deployment_name!r}"
        self._usage = (0, 0)

    def save(self, track: Track) -> None:
        try:
            self._usage = self._board.put.remote(self._fingerprint, track).result(timeout_s=BOARD_TIMEOUT_S)
        except (RayError, TimeoutError) as exc:
            raise OSError(f"the track board did not take the track: {type(exc).__name__}: {exc}") from None

    def load(self, track_id: str) -> Track | None:
        try:
            return self._board.get.remote(self._fingerprint, track_id).result(timeout_s=BOARD_TIMEOUT_S)
        except (RayError, TimeoutError) as exc:
            log.warning("the track board did not answer for track %s (%s: %s); treating it as unknown", track_id, type(exc).__name__, exc)
            return None

    def usage(self) -> tuple[int, int]:
        try:
            self._usage = self._board.usage.remote().result(timeout_s=BOARD_TIMEOUT_S)
        except (RayError, TimeoutError):
            pass  # the last count the board gave
        return self._usage
