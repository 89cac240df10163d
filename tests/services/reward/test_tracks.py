"""The LRU track cache."""

from __future__ import annotations

import numpy as np

from dance.music import MusicFeatures
from dance.reward.runtime import Track
from services.reward.tracks import TrackCache, TrackStore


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


def test_the_memory_bound_drops_the_oldest_tracks_but_keeps_the_newest():
    one = track("a", frames=100).nbytes
    cache = TrackCache(10, max_bytes=int(2.5 * one))
    for name in "abc":
        cache.put(track(name, frames=100))
    assert "a" not in cache and "b" in cache and "c" in cache and cache.nbytes == 2 * one
    cache.put(track("huge", frames=1000))
    assert len(cache) == 1 and "huge" in cache


def stored(name: str, frames: int = 50) -> Track:
    rng = np.random.default_rng(len(name))
    music = MusicFeatures(features=rng.standard_normal((frames, 35)).astype(np.float32), beats=np.array([3, 9]), peaks=np.array([1]), bpm=97.5, source=name)
    return Track(track_id=name, filename=f"{name}.wav", music=music, h=rng.standard_normal((frames, 8)).astype(np.float32), z=rng.standard_normal((frames, 8)).astype(np.float32))


def test_the_store_gives_back_what_it_was_given(tmp_path):
    store = TrackStore(tmp_path / "model", max_bytes=10**9)
    original = stored("abc123")
    store.save(original)
    again = TrackStore(tmp_path / "model", max_bytes=10**9).load("abc123")
    for name in ("h", "z"):
        np.testing.assert_array_equal(getattr(again, name), getattr(original, name))
    np.testing.assert_array_equal(again.music.features, original.music.features)
    np.testing.assert_array_equal(again.music.beats, original.music.beats)
    assert (again.track_id, again.filename, again.music.bpm, again.frames) == ("abc123", "abc123.wav", 97.5, 50)
    assert store.load("unknown") is None and store.load("../model/abc123") is None
    assert store.usage() == (1, (tmp_path / "model" / "abc123.npz").stat().st_size)


def test_the_store_removes_the_least_recently_used_beyond_its_bound_and_unreadable_files(tmp_path):
    import os

    folder = tmp_path / "model"
    size = None
    store = TrackStore(folder, max_bytes=10**9)
    for i, name in enumerate(("t1", "t2", "t3")):
        store.save(stored(name))
        os.utime(folder / f"{name}.npz", (1000 + i, 1000 + i))
        size = (folder / f"{name}.npz").stat().st_size
    store.load("t1")  # now the most recently used
    store.max_bytes = 2 * size
    store.prune()
    assert sorted(p.name for p in folder.glob("*.npz")) == ["t1.npz", "t3.npz"]
    (folder / "t3.npz").write_bytes(b"not a zip")
    assert store.load("t3") is None and not (folder / "t3.npz").exists()
