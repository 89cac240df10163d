"""Music windows m[t-w : t+w] around given frames, the music encoder's input."""

from __future__ import annotations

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
