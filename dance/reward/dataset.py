"""Training and evaluation pairs (flow O_t, music window m[t-w : t+w]) drawn from an extracted store.

Flows stay memory-mapped (only the sampled rows are read); music features are small and kept in
memory, and windows are cut per batch, so no window array is ever materialised for a whole track.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dance.data.store import Store, StoreError
from dance.music import MusicError
from dance.reward.windows import music_windows, stretched_music_windows


class DataError(ValueError):
    """A store that cannot be used for the reward model; the message says why."""


@dataclass(frozen=True)
class Clip:
    """One video of a split: its id, its music's index into ``PairSource.music_ids`` and the number
    of usable frames (music and motion trimmed to the shorter)."""

    video_id: str
    music_index: int
    frames: int


@dataclass
class PairBatch:
    """``flow (N, 2, H, W)`` float32 at the stored size, ``music (N, 2w+1, F)`` float32,
    ``music_index (N,)`` and ``frames (N,)`` int64."""

    flow: np.ndarray
    music: np.ndarray
    music_index: np.ndarray
    frames: np.ndarray


def open_store(path: str | Path, feature_version: str) -> Store:
    """Opens a store for the reward model, refusing a missing folder, an incomplete or empty
    manifest and features of another version than ``feature_version``."""
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"data folder {path} does not exist (make one with python -m dance.data.extract)")
    try:
        store = Store(path)
    except StoreError as error:
        raise DataError(str(error)) from None
    found = store.manifest.get("feature_version")
    if found != feature_version:
        raise DataError(
            f"store {path} has music features of version {found!r}, but this code computes {feature_version!r}; "
            "re-extract the store with python -m dance.data.extract"
        )
    if not store.manifest.get("videos"):
        raise DataError(f"store {path} has an empty manifest (no videos)")
    return store


class PairSource:
    """The clips of one split of a store and the music they dance to."""

    def __init__(self, store: Store, split: str) -> None:
        entries = store.videos(split)
        if not entries:
            raise DataError(f"store {store.path} has no {split!r} videos")
        self.store = store
        self.music_ids = sorted({entry["music_id"] for entry in entries})
        try:
            self.music = [store.music(music_id) for music_id in self.music_ids]
        except (MusicError, StoreError) as error:
            raise DataError(str(error)) from None
        index = {music_id: i for i, music_id in enumerate(self.music_ids)}
        self.clips = []
        for entry in entries:
            music_index = index[entry["music_id"]]
            frames = min(int(entry["frames"]), len(self.music[music_index].features))
            if frames >= 2:  # row 0 is the empty flow of the first frame
                self.clips.append(Clip(entry["video_id"], music_index, frames))
        if not self.clips:
            raise DataError(f"store {store.path} has no {split!r} video longer than one frame")
        self._flows = {clip.video_id: store.flows(clip.video_id) for clip in self.clips}
        self.flow_shape = tuple(self._flows[self.clips[0].video_id].shape[1:])

    def features(self, music_index: int) -> np.ndarray:
        """The ``(T, F)`` features of one song."""
        return self.music[music_index].features

    def window_batch(self, music_index: np.ndarray, frames: np.ndarray, w: int, rates: np.ndarray | None = None) -> np.ndarray:
        """Windows ``(N, 2w+1, F)`` for songs ``music_index (N,)`` at ``frames (N,)``; with
        ``rates (N,)``, of the music played that many times as fast (`stretched_music_windows`)."""
        windows = np.empty((len(frames), 2 * w + 1, self.features(0).shape[1]), np.float32)
        for song in np.unique(music_index):
            rows = music_index == song
            if rates is None:
                windows[rows] = music_windows(self.features(int(song)), frames[rows], w)
            else:
                windows[rows] = stretched_music_windows(self.features(int(song)), frames[rows], w, rates[rows])
        return windows

    def flow_batch(self, clip_index: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Flows ``(N, 2, H, W)`` float32 of clips ``clip_index (N,)`` at ``frames (N,)``."""
        clip_index, frames = np.asarray(clip_index), np.asarray(frames)
        flow = np.empty((len(frames), *self.flow_shape), np.float32)
        # One read per clip (a batch holds a few clips at many times), not one per row.
        for clip in np.unique(clip_index):
            rows = clip_index == clip
            flow[rows] = self._flows[self.clips[int(clip)].video_id][frames[rows]]
        return flow

    def pairs(self, clip_index: np.ndarray, frames: np.ndarray, w: int, rates: np.ndarray | None = None) -> PairBatch:
        """Aligned pairs for clips ``clip_index (N,)`` at ``frames (N,)``. With ``rates (N,)``, each
        pair is of the clip played that many times as fast: the music window is resampled in time
        and the flow, a displacement per frame, is scaled by the rate."""
        music_index = np.array([self.clips[c].music_index for c in clip_index], dtype=np.int64)
        flow = self.flow_batch(clip_index, frames)
        if rates is not None:
            flow *= np.asarray(rates, dtype=np.float32)[:, None, None, None]
        return PairBatch(
            flow=flow,
            music=self.window_batch(music_index, frames, w, rates),
            music_index=music_index,
            frames=np.asarray(frames, dtype=np.int64),
        )

    def random_clips(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``(n,)`` clip indices drawn in proportion to the clips' usable frames."""
        lengths = np.array([clip.frames - 1 for clip in self.clips], dtype=np.float64)
        return rng.choice(len(self.clips), size=n, p=lengths / lengths.sum())

    def random_frames(self, rng: np.random.Generator, clip_index: np.ndarray) -> np.ndarray:
        """One uniformly drawn usable frame (1 .. frames-1) per clip in ``clip_index (N,)``."""
        return np.array([rng.integers(1, self.clips[c].frames) for c in clip_index], dtype=np.int64)

    def sample(self, rng: np.random.Generator, batch_size: int, times_per_clip: int, w: int, tempo_stretch: float = 1.0) -> PairBatch:
        """A training batch: ``batch_size / times_per_clip`` clips drawn in proportion to their
        length, each at ``times_per_clip`` random frames, so the negatives of a pair are other
        clips and other times of the same clip. With ``tempo_stretch > 1`` each clip is played at
        a rate drawn log-uniformly in ``1/tempo_stretch .. tempo_stretch`` (a new tempo)."""
        n_clips = -(-batch_size // times_per_clip)
        clip_index = np.repeat(self.random_clips(rng, n_clips), times_per_clip)[:batch_size]
        frames = self.random_frames(rng, clip_index)
        rates = None
        if tempo_stretch > 1.0:
            span = np.log(tempo_stretch)
            rates = np.repeat(np.exp(rng.uniform(-span, span, n_clips)), times_per_clip)[:batch_size]
        return self.pairs(clip_index, frames, w, rates)
