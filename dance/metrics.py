"""Motion-music metrics of the paper's Table 1: kinematic beats, BeatAlign and F1 at note lengths.

Kinematic beats are the local minima of kinematic speed (FACT). BeatAlign is the mean over
kinematic beats of exp(-d^2 / (2 sigma^2)), d the distance in frames to the nearest music beat.
F1@note: a kinematic beat is a true positive when its nearest music beat is closer than the
note's length; precision is over kinematic beats, recall over music beats with each music beat
matched to at most one kinematic beat. All scores are 0.0, not NaN, when a side has no beats.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import argrelextrema

from dance.music import FPS, MusicFeatures

BEAT_ORDER = 10  # frames on each side a minimum must beat (FACT at 60 FPS)
ALIGN_SIGMA = 3.0  # frames
# Note lengths scored, as fractions of a quarter note: 1/16 note = quarter / 4, and so on.
NOTE_FRACTIONS = {"f1_16": 1 / 4, "f1_32": 1 / 8, "f1_64": 1 / 16}
# Speed differences below this fraction of the largest speed are float noise, not motion: a still
# or uniformly moving agent must have no beats even when its positions carry rounding errors.
_FLAT_TOLERANCE = 1e-9


def kinematic_speed(x: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Sum over joints of the velocity norm, per frame.

    x: (T, J, D) positions at ``fps``. Returns (T,) in position units per second; velocities are
    central differences (one-sided at the ends), so a minimum sits on the frame it happens at.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 3:
        raise ValueError(f"positions must have shape (T, J, D), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("positions contain NaN or Inf")
    if x.shape[0] < 2:
        return np.zeros(x.shape[0])
    velocity = np.gradient(x, axis=0) * fps
    return np.linalg.norm(velocity, axis=2).sum(axis=1)


def kinematic_beats(x: np.ndarray, order: int = BEAT_ORDER) -> np.ndarray:
    """Frames of the local minima of kinematic speed.

    x: positions (T, J, D) or a speed curve (T,). A frame is a beat when its speed is lower than
    at each of the ``order`` frames on either side (the ends of the curve never are). Returns
    (B,) int64, sorted; empty for a still or constant-speed motion and for T <= 2 * order.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 3:
        speed = kinematic_speed(x)
    elif x.ndim == 1:
        if not np.isfinite(x).all():
            raise ValueError("speed curve contains NaN or Inf")
        speed = x
    else:
        raise ValueError(f"expected positions (T, J, D) or speed (T,), got shape {x.shape}")
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    if speed.size == 0:
        return np.zeros(0, dtype=np.int64)
    tolerance = _FLAT_TOLERANCE * float(np.abs(speed).max())
    (minima,) = argrelextrema(speed, lambda a, b: a < b - tolerance, order=order)
    return minima.astype(np.int64)


def beat_align_score(motion_beats: np.ndarray, music_beats: np.ndarray,
                     sigma: float = ALIGN_SIGMA) -> float:
    """Mean over kinematic beats (B,) of exp(-d^2 / (2 sigma^2)), d = frames to the nearest music
    beat (M,). 0.0 when either side has no beats."""
    motion, music = _frames(motion_beats), _frames(music_beats)
    if motion.size == 0 or music.size == 0:
        return 0.0
    d = _nearest_distance(motion, music)
    return float(np.mean(np.exp(-(d ** 2) / (2.0 * sigma ** 2))))


def beat_f1(motion_beats: np.ndarray, music_beats: np.ndarray,
            tolerance_frames: float) -> tuple[float, float, float]:
    """(precision, recall, f1) of kinematic beats (B,) against music beats (M,).

    Precision: fraction of kinematic beats whose nearest music beat is closer than
    ``tolerance_frames`` (strictly). Recall: the largest number of music beats that can be paired
    one-to-one with kinematic beats closer than the tolerance, over the number of music beats.
    Each is 0.0 when its denominator is; f1 is 0.0 when precision + recall is.
    """
    motion, music = _frames(motion_beats), _frames(music_beats)
    if motion.size == 0 or music.size == 0:
        return 0.0, 0.0, 0.0
    precision = float(np.mean(_nearest_distance(motion, music) < tolerance_frames))
    recall = _max_matching(motion, music, tolerance_frames) / music.size
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, float(recall), float(f1)


def note_frames(bpm: float, fraction: float, fps: float = FPS) -> float:
    """Length in frames of ``fraction`` of a quarter note at ``bpm`` (quarter = 60 / bpm s)."""
    return 60.0 / bpm * fraction * fps


def motion_music_scores(motion_beats: np.ndarray,
                        music: MusicFeatures) -> dict[str, dict[str, float]]:
    """Table 1 scores of kinematic beats (B,) against the track's beats and onset peaks.

    Returns {"beat": {"f1_16", "f1_32", "f1_64", "align"}, "peak": {same}}. Note lengths come
    from ``music.bpm`` at ``music.fps``; F1s are 0.0 when the track has no tempo (bpm <= 0).
    """
    scores: dict[str, dict[str, float]] = {}
    for name, targets in (("beat", music.beats), ("peak", music.peaks)):
        row = {}
        for key, fraction in NOTE_FRACTIONS.items():
            if music.bpm > 0 and np.isfinite(music.bpm):
                row[key] = beat_f1(motion_beats, targets,
                                   note_frames(music.bpm, fraction, music.fps))[2]
            else:
                row[key] = 0.0
        row["align"] = beat_align_score(motion_beats, targets)
        scores[name] = row
    return scores


def _frames(beats: np.ndarray) -> np.ndarray:
    """Sorted unique frame indices from any 1-D array-like (a beat listed twice is one beat)."""
    beats = np.asarray(beats)
    if beats.ndim > 1:
        raise ValueError(f"beats must be a 1-D list of frame indices, got shape {beats.shape}")
    return np.unique(beats.astype(np.float64).reshape(-1))


def _nearest_distance(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(len(points),) distance from each point to its nearest target; targets sorted, non-empty."""
    right = np.clip(np.searchsorted(targets, points), 0, targets.size - 1)
    left = np.clip(right - 1, 0, targets.size - 1)
    return np.minimum(np.abs(points - targets[left]), np.abs(points - targets[right]))


def _max_matching(a: np.ndarray, b: np.ndarray, tolerance: float) -> int:
    """Size of a maximum one-to-one matching of sorted a and b with |a_i - b_j| < tolerance.

    On a line the two-pointer sweep is optimal: pairing the leftmost still-unmatched points
    whenever they are close enough never blocks a larger matching (an exchange argument).
    """
    i = j = matched = 0
    while i < a.size and j < b.size:
        if abs(a[i] - b[j]) < tolerance:
            matched += 1
            i += 1
            j += 1
        elif a[i] < b[j]:
            i += 1
        else:
            j += 1
    return matched
