"""The songs agents dance to: a folder of audio files registered once with the reward service.

Each track's per-frame music embedding h^m (T, 512) is fetched once, here in the main process, so
that the VecEnv wrapper can build observations ``[h^m_t ; s_t]`` without a request per step.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dance.data.store import MANIFEST
from dance.music import AUDIO_SUFFIXES
from flowdance_client import RewardScorer, TrackInfo


class MusicLibraryError(ValueError):
    """No usable audio: the message names the folder or file and the reason."""


def audio_files(folder: str | Path) -> list[Path]:
    """Audio files directly inside ``folder`` (`AUDIO_SUFFIXES`), sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MusicLibraryError(f"music folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in AUDIO_SUFFIXES)
    if not files:
        raise MusicLibraryError(f"no audio files ({', '.join(AUDIO_SUFFIXES)}) in {folder}")
    return files


def keep_split(files: Sequence[Path], store: str | Path, split: str) -> list[Path]:
    """``files`` less the songs that the extracted ``store``'s manifest puts in another split.

    Songs are matched by file stem (the music id); songs the manifest does not list are kept,
    so a folder of one's own music is used whole. Without a complete store, all files are kept.
    """
    manifest = Path(store) / MANIFEST
    if not manifest.is_file():
        return list(files)
    splits = {music_id: entry.get("split") for music_id, entry in json.loads(manifest.read_text()).get("music", {}).items()}
    kept = [path for path in files if splits.get(path.stem, split) == split]
    if not kept:
        raise MusicLibraryError(f"none of the {len(files)} songs is in the {split!r} split of {manifest}")
    return kept


@dataclass(frozen=True)
class LibraryTrack:
    """A registered track: its service info, source file and h^m ``(frames, 512)`` float32."""

    info: TrackInfo
    path: Path
    embeddings: np.ndarray

    @property
    def frames(self) -> int:
        """Music frames the agent can dance to (the shorter of the track and its embeddings)."""
        return min(self.info.frames, len(self.embeddings))


class MusicLibrary:
    """Tracks by id, with a lookup of h^m for a batch of (track, frame) positions."""

    def __init__(self, tracks: Sequence[LibraryTrack]):
        if not tracks:
            raise MusicLibraryError("a music library needs at least one track")
        self.tracks = {track.info.track_id: track for track in tracks}
        dims = {track.embeddings.shape[1] for track in tracks}
        if len(dims) != 1:
            raise MusicLibraryError(f"tracks disagree on the embedding size: {sorted(dims)}")
        self.embedding_dim = dims.pop()

    @classmethod
    def register(cls, client: RewardScorer, files: Sequence[str | Path], progress: bool = True) -> MusicLibrary:
        """Register every file with the reward service and fetch its embeddings (once per file)."""
        tracks = []
        for path in tqdm(list(files), desc="registering music", unit="track", disable=not progress):
            info = client.register_track(path)
            tracks.append(LibraryTrack(info, Path(path), client.track_embeddings(info.track_id)))
        return cls(tracks)

    def episodes(self) -> list[tuple[str, int]]:
        """``(track_id, frames)`` for each track, as the envs' `MusicEpisodes` take them."""
        return [(track_id, track.frames) for track_id, track in self.tracks.items()]

    def music_observation(self, track_ids: Sequence[str], frames: Sequence[int]) -> np.ndarray:
        """h^m at each ``(track_ids[i], frames[i])``: ``(N, embedding_dim)`` float32."""
        return np.stack([self.tracks[t].embeddings[f] for t, f in zip(track_ids, frames, strict=True)]).astype(np.float32)
