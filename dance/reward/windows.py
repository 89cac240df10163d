"""Music windows m[t-w : t+w] around given frames, the music encoder's input."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np


def music_windows(features: np.ndarray, frames: np.ndarray, w: int) -> np.ndarray:
    """Windows ``(N, 2w+1, F)`` float32 of ``features (T, F)`` centred on ``frames (N,)``.

    Window n holds rows ``frames[n]-w .. frames[n]+w``; rows outside ``0 .. T-1`` are zeros, so
    frames near (or past) either end of the track are valid too.
    """
    features = np.asarray(features, dtype=np.float32)
    if features.ndim != 2:
        raise ValueError(f"features must be (T, F); got shape {features.shape}")
    if w < 0:
        raise ValueError(f"window half-width w must be >= 0; got {w}")
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    rows = frames[:, None] + np.arange(-w, w + 1)
    inside = (rows >= 0) & (rows < len(features))
    windows = np.zeros((len(frames), 2 * w + 1, features.shape[1]), dtype=np.float32)
    windows[inside] = features[rows[inside]]
    return windows


def track_windows(features: np.ndarray, w: int, chunk: int) -> Iterator[np.ndarray]:
    """`music_windows` for every frame of a track ``features (T, F)``, ``chunk`` frames at a time:
    ``(<= chunk, 2w+1, F)`` arrays in frame order, what a track's per-frame music embedding is made from."""
    frames = np.arange(len(features))
    for start in range(0, len(frames), chunk):
        yield music_windows(features, frames[start : start + chunk], w)


# Columns of the AIST++ feature that mark events (onset peaks, beats) rather than sample a signal:
# resampled in time they move to the nearest new frame instead of being interpolated away.
EVENT_COLUMNS = (33, 34)
SIGNAL_COLUMNS = slice(0, EVENT_COLUMNS[0])
"""The columns before the events sample a signal: onset strength, MFCC, chroma."""


def stretched_music_windows(features: np.ndarray, frames: np.ndarray, w: int, rates: np.ndarray) -> np.ndarray:
    """Windows ``(N, 2w+1, F)`` float32 of the music played ``rates (N,)`` times as fast, centred
    on ``frames (N,)``: row ``k`` holds the features at original time ``frames[n] + rates[n] * k``.

    Signal columns are linearly interpolated; each event (one-hot column of `EVENT_COLUMNS`) at
    original frame ``f`` lands on row ``round((f - frames[n]) / rates[n])``. Outside the track
    rows are zeros, as in `music_windows`; rates of 1 give `music_windows` exactly.
    """
    features = np.asarray(features, dtype=np.float32)
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    rates = np.asarray(rates, dtype=np.float64).reshape(-1)
    if len(rates) != len(frames) or not np.all(rates > 0):
        raise ValueError(f"need one positive rate per frame; got {len(rates)} rates for {len(frames)} frames")
    offsets = np.arange(-w, w + 1)
    position = frames[:, None] + rates[:, None] * offsets  # (N, 2w+1) original frame, fractional
    inside = (position > -1) & (position < len(features))
    low = np.clip(np.floor(position).astype(np.int64), 0, len(features) - 1)
    high = np.clip(low + 1, 0, len(features) - 1)
    frac = (position - np.floor(position))[..., None].astype(np.float32)
    # Between -1 and 0 (or past the last row) one neighbour is outside the track, where rows are zeros.
    low_weight = np.where((np.floor(position) >= 0)[..., None], 1.0 - frac, 0.0)
    high_weight = np.where((np.floor(position) + 1 <= len(features) - 1)[..., None], frac, 0.0)
    windows = (features[low] * low_weight + features[high] * high_weight).astype(np.float32)
    windows[~inside] = 0.0
    events = [np.flatnonzero(features[:, c] > 0.5) for c in EVENT_COLUMNS]
    windows[..., list(EVENT_COLUMNS)] = 0.0
    for n, (t, r) in enumerate(zip(frames, rates)):
        for column, at in zip(EVENT_COLUMNS, events):
            rows = np.rint((at - t) / r).astype(np.int64)
            rows = rows[np.abs(rows) <= w]
            windows[n, rows + w, column] = 1.0
    return windows
