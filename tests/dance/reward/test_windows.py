import numpy as np
import pytest

from dance.reward.windows import music_windows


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
