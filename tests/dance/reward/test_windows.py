import numpy as np
import pytest

from dance.reward.windows import music_windows, stretched_music_windows, track_windows


def test_windows_hold_the_rows_around_each_frame_and_zeros_outside_the_track():
    # Row t of the track is [t, 10 t], so every window value says which row it came from.
    features = np.stack([np.arange(6), 10 * np.arange(6)], axis=1).astype(np.float32)
    windows = music_windows(features, np.array([0, 3, 5, 8]), w=2)
    assert windows.shape == (4, 5, 2) and windows.dtype == np.float32
    assert windows[0, :, 0].tolist() == [0, 0, 0, 1, 2]  # rows -2, -1 are outside: zeros
    assert windows[1, :, 0].tolist() == [1, 2, 3, 4, 5]
    assert windows[1, :, 1].tolist() == [10, 20, 30, 40, 50]
    assert windows[2, :, 0].tolist() == [3, 4, 5, 0, 0]
    assert windows[3].tolist() == [[0, 0]] * 5  # centred past the end: all zeros


def test_window_of_half_width_zero_is_the_row_itself():
    features = np.random.default_rng(0).standard_normal((7, 35)).astype(np.float32)
    assert np.array_equal(music_windows(features, np.arange(7), 0)[:, 0], features)


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="features must be"):
        music_windows(np.zeros(5), np.array([1]), 2)
    with pytest.raises(ValueError, match="w must be"):
        music_windows(np.zeros((5, 3)), np.array([1]), -1)


def test_stretched_windows_sample_the_music_played_faster_or_slower():
    # Column 0 is the frame index itself, so a window says which original times it sampled.
    features = np.zeros((100, 35), np.float32)
    features[:, 0] = np.arange(100)
    features[[40, 52, 61], 34] = 1.0  # beats
    features[45, 33] = 1.0  # an onset peak
    windows = stretched_music_windows(features, np.array([40, 40, 97]), 4, np.array([2.0, 0.5, 1.0]))
    np.testing.assert_allclose(windows[0, :, 0], [32, 34, 36, 38, 40, 42, 44, 46, 48])  # twice as fast
    np.testing.assert_allclose(windows[1, :, 0], [38, 38.5, 39, 39.5, 40, 40.5, 41, 41.5, 42])  # half as fast
    np.testing.assert_allclose(windows[2, :, 0], [93, 94, 95, 96, 97, 98, 99, 0, 0])  # past the end: zeros
    # Events move to the nearest new row: at rate 2 the beats at 40 and 52 are rows 0 and +6 (outside
    # +-4), the peak at 45 is row +2.5 -> +2; at rate 0.5 only the beat at 40 is within 2 frames.
    assert np.flatnonzero(windows[0, :, 34]).tolist() == [4] and np.flatnonzero(windows[0, :, 33]).tolist() == [6]
    assert np.flatnonzero(windows[1, :, 34]).tolist() == [4] and not windows[1, :, 33].any()


def test_stretched_windows_at_rate_one_are_the_plain_windows():
    rng = np.random.default_rng(0)
    features = rng.standard_normal((80, 35)).astype(np.float32)
    features[:, 33:] = rng.random((80, 2)) < 0.1
    frames = np.array([0, 3, 40, 79, 90])
    np.testing.assert_array_equal(stretched_music_windows(features, frames, 6, np.ones(5)), music_windows(features, frames, 6))
    with pytest.raises(ValueError, match="positive rate"):
        stretched_music_windows(features, frames, 6, np.ones(4))


def test_track_windows_cover_every_frame_in_order():
    features = np.random.default_rng(1).standard_normal((70, 35)).astype(np.float32)
    chunks = list(track_windows(features, 5, 32))
    assert [len(c) for c in chunks] == [32, 32, 6]
    np.testing.assert_array_equal(np.concatenate(chunks), music_windows(features, np.arange(70), 5))
