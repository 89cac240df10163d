"""Registered tracks: an LRU cache in memory bounded by count and bytes, and an optional store
behind it (`TrackStorage`): on disk (bounded by bytes), which a restarted service reads back, or
shared by the replicas of a Ray Serve deployment (services.cluster.tracks)."""

from __future__ import annotations

import collections
import logging
import os
import tempfile
import threading
from pathlib import Path
from typing import Protocol

import numpy as np

from dance.music import MusicFeatures
from dance.reward.runtime import Track

log = logging.getLogger("flowdance.services.reward")
STORE_SUFFIX = ".npz"
# Track ids are content hashes (32 hex digits); anything longer is no id of ours and too long a file name.
MAX_ID_CHARS = 64


class TrackCache:
    """At most ``capacity`` tracks and ``max_bytes`` of arrays by id, least recently used dropped
    (the newest track stays even when it alone is larger). Used from the event loop only, so it
    needs no lock."""

    def __init__(self, capacity: int, max_bytes: int | None = None) -> None:
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.nbytes = 0
        self._tracks: collections.OrderedDict[str, Track] = collections.OrderedDict()

    def get(self, track_id: str) -> Track | None:
        track = self._tracks.get(track_id)
        if track is not None:
            self._tracks.move_to_end(track_id)
        return track

    def put(self, track: Track) -> None:
        old = self._tracks.pop(track.track_id, None)
        if old is not None:
            self.nbytes -= old.nbytes
        self._tracks[track.track_id] = track
        self.nbytes += track.nbytes
        while len(self._tracks) > 1 and (len(self._tracks) > self.capacity or (self.max_bytes is not None and self.nbytes > self.max_bytes)):
            _, dropped = self._tracks.popitem(last=False)
            self.nbytes -= dropped.nbytes

    def __len__(self) -> int:
        return len(self._tracks)

    def __contains__(self, track_id: str) -> bool:
        return track_id in self._tracks


class TrackStorage(Protocol):
    """Where registered tracks are kept beyond the memory cache. Blocking: the service calls it
    from worker threads, never from the event loop."""

    kind: str
    """The ``cache`` label of its gauges (flowdance_cache_entries/bytes)."""
    location: str
    """Where it keeps tracks, for messages."""

    def save(self, track: Track) -> None:
        """Keep ``track``; OSError when it cannot (the track is still served from memory)."""

    def load(self, track_id: str) -> Track | None:
        """The kept track, or None when it has none by that id."""

    def usage(self) -> tuple[int, int]:
        """(tracks, bytes) kept."""


class TrackStore:
    """Tracks as ``<folder>/<track_id>.npz``, at most ``max_bytes`` in all (oldest use dropped).

    The caller gives a folder per model (embeddings belong to one export). Files are written to a
    temporary name and renamed, so a service killed mid-write leaves no half file under a track's
    name. Blocking: call it from a worker thread.
    """

    kind = "tracks_disk"

    def __init__(self, folder: Path, max_bytes: int) -> None:
        self.folder = folder
        self.location = str(folder)
        self.max_bytes = max_bytes
        self.folder.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()

    def _path(self, track_id: str) -> Path:
        return self.folder / f"{track_id}{STORE_SUFFIX}"

    def save(self, track: Track) -> None:
        music = track.music
        fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".partial-", suffix=STORE_SUFFIX)
        try:
            with os.fdopen(fd, "wb") as out:
                np.savez(
                    out, features=music.features, beats=music.beats, peaks=music.peaks, bpm=np.float64(music.bpm),
                    fps=np.float64(music.fps), h=track.h, z=track.z, filename=np.str_(track.filename), track_id=np.str_(track.track_id),
                )
            os.replace(tmp, self._path(track.track_id))
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self.prune()

    def load(self, track_id: str) -> Track | None:
        """The stored track, or None when absent or unreadable (an unreadable file is removed)."""
        if not (track_id.isascii() and track_id.isalnum() and len(track_id) <= MAX_ID_CHARS):
            return None
        path = self._path(track_id)
        try:
            with np.load(path, allow_pickle=False) as data:
                music = MusicFeatures(
                    features=data["features"], beats=data["beats"], peaks=data["peaks"], bpm=float(data["bpm"]),
                    fps=float(data["fps"]), source=str(data["filename"]),
                )
                track = Track(track_id=str(data["track_id"]), filename=str(data["filename"]), music=music, h=data["h"], z=data["z"])
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError) as exc:
            log.warning("dropping unreadable stored track %s: %s", path.name, exc)
            path.unlink(missing_ok=True)
            return None
        if track.track_id != track_id:
            return None
        os.utime(path)  # its mtime is its last use, which prune() goes by
        return track

    def usage(self) -> tuple[int, int]:
        """(tracks, bytes) on disk."""
        files = self._files()
        return len(files), sum(size for _, size, _ in files)

    def _files(self) -> list[tuple[float, int, Path]]:
        out = []
        for path in self.folder.glob(f"*{STORE_SUFFIX}"):
            if path.name.startswith(".partial-"):
                continue
            try:
                stat = path.stat()
            except FileNotFoundError:
                continue
            out.append((stat.st_mtime, stat.st_size, path))
        return out

    def prune(self) -> None:
        """Remove the least recently used tracks until the store fits in max_bytes (the newest stays)."""
        with self._lock:
            files = sorted(self._files())
            total = sum(size for _, size, _ in files)
            for _, size, path in files[:-1]:
                if total <= self.max_bytes:
                    break
                path.unlink(missing_ok=True)
                total -= size
