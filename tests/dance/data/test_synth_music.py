"""dance.data.synth_music: the wav it writes, its ground truth, and that the music has the beats
and structure it claims (checked with librosa directly, not with dance.music)."""

import json
import time

import librosa
import numpy as np
import pytest
import soundfile as sf
from scipy.stats import spearmanr

from dance.data.synth_music import GENRES, PHRASE_BARS, SR, STYLES, synth_track

HOP = 512


def _frame_rms(y):
    """(F,) RMS per 512 samples, computed here independently of the generator."""
    n = y.size // HOP
    return np.sqrt((y[: n * HOP].reshape(n, HOP) ** 2).mean(axis=1))


def test_writes_mono_16_bit_wav_at_the_rate(tmp_path):
    track = synth_track(tmp_path / "out" / "mPO1.wav", bpm=90, genre="PO", seconds=5, seed=0)
    info = sf.info(track.path)
    assert (info.channels, info.samplerate, info.subtype, info.format) == (1, SR, "PCM_16", "WAV")
    assert info.frames == 5 * SR
    y, _ = sf.read(track.path)
    assert 0.5 < np.abs(y).max() <= 0.9  # normalised to -1 dBFS, not clipped
    assert sorted(p.name for p in track.path.parent.iterdir()) == ["mPO1.json", "mPO1.wav"]


def test_other_sample_rates(tmp_path):
    track = synth_track(tmp_path / "a.wav", bpm=120, genre="HO", seconds=2, seed=0, sr=22050)
    assert sf.info(track.path).samplerate == 22050 and sf.info(track.path).frames == 44100


def test_beat_times_are_the_quarter_notes_after_a_lead_in(tmp_path):
    track = synth_track(tmp_path / "a.wav", bpm=140, genre="KR", seconds=10, seed=0)
    beat = 60 / 140
    lead = track.beat_times[0]
    assert 0.0 <= lead < beat
    # Beats at lead + k * 60/140 s for every k that still falls inside the 10 s.
    expected = lead + np.arange(int(np.ceil((10 - lead) / beat))) * beat
    np.testing.assert_allclose(track.beat_times, expected)
    assert track.beat_times[-1] < 10.0
    assert (track.bpm, track.genre, track.seconds, track.seed) == (140.0, "KR", 10.0, 0)
    assert track.accents.shape == track.beat_times.shape
    # Nothing sounds before the first beat.
    y, sr = sf.read(track.path)
    assert np.abs(y[: int(lead * sr) - 1]).max(initial=0.0) == 0.0


def test_same_tempo_songs_do_not_share_a_beat_grid(tmp_path):
    leads = {synth_track(tmp_path / f"{seed}.wav", bpm=120, genre="PO", seconds=3, seed=seed).beat_times[0]
             for seed in range(6)}
    assert len(leads) == 6


def test_sidecar_json_holds_config_and_truth(tmp_path):
    track = synth_track(tmp_path / "mJS2.wav", bpm=100, genre="JS", seconds=3, seed=5)
    sidecar = json.loads((tmp_path / "mJS2.json").read_text())
    assert sidecar["config"] == {"bpm": 100.0, "genre": "JS", "seconds": 3.0, "seed": 5, "sr": SR}
    np.testing.assert_allclose(sidecar["beat_times"], track.beat_times)
    np.testing.assert_allclose(sidecar["accents"], track.accents)


def test_deterministic_for_a_seed(tmp_path):
    a = synth_track(tmp_path / "a.wav", bpm=110, genre="LO", seconds=4, seed=11)
    b = synth_track(tmp_path / "b.wav", bpm=110, genre="LO", seconds=4, seed=11)
    c = synth_track(tmp_path / "c.wav", bpm=110, genre="LO", seconds=4, seed=12)
    assert a.path.read_bytes() == b.path.read_bytes()
    np.testing.assert_array_equal(a.accents, b.accents)
    assert a.path.read_bytes() != c.path.read_bytes()


def test_every_aist_genre_has_a_style_and_they_sound_different(tmp_path):
    assert set(STYLES) == set(GENRES) == {"BR", "PO", "LO", "MH", "LH", "HO", "WA", "KR", "JS",
                                          "JB"}
    tracks = [synth_track(tmp_path / f"{g}.wav", bpm=120, genre=g, seconds=2, seed=0)
              for g in GENRES]
    assert len({t.path.read_bytes() for t in tracks}) == len(GENRES)


def test_a_30_s_track_takes_well_under_a_second(tmp_path):
    start = time.perf_counter()
    synth_track(tmp_path / "a.wav", bpm=128, genre="WA", seconds=30, seed=0)
    elapsed = time.perf_counter() - start
    # Measured ~0.1 s; the bound leaves room for a busy shared machine.
    assert elapsed < 1.0, f"{elapsed:.2f} s"


@pytest.mark.parametrize("genre", GENRES)
def test_librosa_tracks_the_true_beats_in_every_genre(tmp_path, genre):
    track = synth_track(tmp_path / "a.wav", bpm=120, genre=genre, seconds=12, seed=4)
    y, sr = sf.read(track.path, dtype="float32")
    _, beats = librosa.beat.beat_track(y=y, sr=sr, hop_length=HOP, start_bpm=120)
    truth = np.round(track.beat_times * sr / HOP)  # the 60 FPS frame each true beat falls in
    # librosa trims weak beats at the start: score from 2 s (120 frames) on.
    truth, beats = truth[truth >= 120], beats[beats >= 120]
    hit = [np.abs(truth - b).min() <= 2 for b in beats]
    found = [np.abs(beats - t).min() <= 2 for t in truth]
    assert np.mean(hit) >= 0.9 and np.mean(found) >= 0.9


def test_louder_accents_are_louder_beats(tmp_path):
    for genre in GENRES:
        track = synth_track(tmp_path / "a.wav", bpm=120, genre=genre, seconds=20, seed=1)
        y, sr = sf.read(track.path)
        starts = np.round(track.beat_times * sr).astype(int)
        beat_rms = [np.sqrt(np.mean(y[s:s + 1500] ** 2)) for s in starts]  # ~50 ms after
        assert spearmanr(track.accents, beat_rms)[0] > 0.3, genre


def test_accents_are_in_range_strongest_on_downbeats_and_vary_per_bar(tmp_path):
    track = synth_track(tmp_path / "a.wav", bpm=100, genre="BR", seconds=40, seed=2)
    bars = track.accents[: track.accents.size // 4 * 4].reshape(-1, 4)
    assert ((0 <= track.accents) & (track.accents <= 1)).all()
    assert (bars.argmax(axis=1) == 0).all()
    assert np.ptp(bars[:, 0]) > 0.1


def test_calm_phrases_have_fewer_onsets(tmp_path):
    # Bars 8-15 of every 16 are the calm section: thinner hats and melody, so fewer onsets.
    calm_total = busy_total = 0
    for genre in GENRES:
        track = synth_track(tmp_path / "a.wav", bpm=120, genre=genre, seconds=32, seed=3)
        y, sr = sf.read(track.path, dtype="float32")
        onsets = librosa.onset.onset_detect(y=y, sr=sr, hop_length=HOP, units="time")
        bar = (onsets // (4 * 60 / 120)).astype(int)  # 2 s per bar
        calm = (bar // PHRASE_BARS) % 2 == 1
        calm_total += calm.sum()
        busy_total += (~calm).sum()
    # 32 s at 120 BPM is 16 bars: 8 busy, then 8 calm.
    assert calm_total < 0.85 * busy_total


def test_energy_follows_the_loudness_of_the_file(tmp_path):
    track = synth_track(tmp_path / "a.wav", bpm=95, genre="MH", seconds=15, seed=6)
    y, sr = sf.read(track.path)
    rms = _frame_rms(y)
    centres = (np.arange(rms.size) + 0.5) * HOP / sr
    energy = track.energy(centres)
    assert energy.shape == rms.shape
    assert ((0 <= energy) & (energy <= 1)).all() and energy.max() > 0.9
    assert np.corrcoef(energy, rms)[0, 1] > 0.8
    assert track.energy(-1.0) == 0.0 and track.energy(100.0) == 0.0
    assert track.energy(np.zeros((2, 3))).shape == (2, 3)


@pytest.mark.parametrize("kwargs, message", [
    ({"genre": "XX"}, "unknown genre 'XX'"),
    ({"bpm": 10}, "bpm must be within 40..240"),
    ({"seconds": 0}, "seconds must be positive"),
    ({"sr": 0}, "sr must be positive"),
    ({"seed": -1}, "seed must be a non-negative integer"),
])
def test_bad_arguments(tmp_path, kwargs, message):
    args = {"bpm": 120, "genre": "HO", "seconds": 2, "seed": 0} | kwargs
    with pytest.raises(ValueError, match=message):
        synth_track(tmp_path / "a.wav", **args)
    assert not (tmp_path / "a.wav").exists()
