import numpy as np

from dance.music import FEATURE_VERSION
from dance.reward.dataset import PairSource, open_store


def test_tempo_stretched_batches_play_each_clip_at_one_rate(tiny_store):
    source = PairSource(open_store(tiny_store, FEATURE_VERSION), "train")
    # The same seed draws the same clips and frames; stretching only adds the rates after them.
    plain = source.sample(np.random.default_rng(0), 32, 8, 10)
    stretched = source.sample(np.random.default_rng(0), 32, 8, 10, tempo_stretch=1.5)
    np.testing.assert_array_equal(plain.frames, stretched.frames)
    moving = np.abs(plain.flow).reshape(32, -1).max(1) > 0.05
    assert moving.sum() > 16
    # Flow is a displacement per frame: scaled by the clip's rate, one rate per clip, in 1/1.5 .. 1.5.
    rates = np.array([np.median(s[np.abs(p) > 0.05] / p[np.abs(p) > 0.05]) if m else np.nan
                      for s, p, m in zip(stretched.flow, plain.flow, moving)])
    for clip in range(4):
        clip_rates = rates[clip * 8 : (clip + 1) * 8]
        clip_rates = clip_rates[np.isfinite(clip_rates)]
        np.testing.assert_allclose(clip_rates, clip_rates[0], rtol=1e-3)
        assert 1 / 1.5 <= clip_rates[0] <= 1.5
    assert np.ptp(rates[np.isfinite(rates)]) > 0.01
    # The centre row of each window is the music at the frame itself, whatever the rate.
    w = 10
    np.testing.assert_allclose(stretched.music[:, w, :33], plain.music[:, w, :33], atol=1e-5)
