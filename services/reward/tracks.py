"""The track cache: per-frame music embeddings of registered audio, least recently used dropped."""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from dance.music import MusicFeatures


@dataclass(frozen=True)
class Track:
    """One registered track: its features and the music encoder's h, z for every frame (T, D)."""

    track_id: str
    filename: str
    music: MusicFeatures
    h: np.ndarray
    z: np.ndarray

    @property
    def frames(self) -> int:
        return len(self.music.features)


class TrackCache:
    """At most ``capacity`` tracks by id. Used from the event loop only, so it needs no lock."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._tracks: collections.OrderedDict[str, Track] = collections.OrderedDict()

    def get(self, track_id: str) -> Track | None:
        track = self._tracks.get(track_id)
        if track is not None:
            self._tracks.move_to_end(track_id)
        return track

    def put(self, track: Track) -> None:
        self._tracks[track.track_id] = track
        self._tracks.move_to_end(track.track_id)
        while len(self._tracks) > self.capacity:
            self._tracks.popitem(last=False)

    def __len__(self) -> int:
        return len(self._tracks)

    def __contains__(self, track_id: str) -> bool:
        return track_id in self._tracks
