"""The LRU track cache."""

from __future__ import annotations

import numpy as np

from dance.music import MusicFeatures
from services.reward.tracks import Track, TrackCache


def track(name: str, frames: int = 3) -> Track:
    music = MusicFeatures(features=np.zeros((frames, 35), np.float32), beats=np.array([0]), peaks=np.array([1]), bpm=120.0, source=name)
    return Track(track_id=name, filename=f"{name}.wav", music=music, h=np.zeros((frames, 4)), z=np.zeros((frames, 4)))


def test_keeps_the_most_recently_used_tracks():
    cache = TrackCache(2)
    cache.put(track("a"))
    cache.put(track("b"))
    assert cache.get("a").track_id == "a"  # a is now the most recent
    cache.put(track("c"))
    assert "b" not in cache and "a" in cache and "c" in cache and len(cache) == 2
    assert cache.get("b") is None


def test_frames_is_the_feature_length():
    assert track("a", frames=181).frames == 181
