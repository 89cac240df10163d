"""dance.music on real audio files: generated tracks with known beats, written as wav/flac/ogg/mp3."""

import librosa
import numpy as np
import pytest
import soundfile as sf

import dance.beats
import dance.music
from dance.data.synth_music import synth_track
from dance.music import FEATURE_VERSION, FPS, HOP, N_FEATURES, SR, MusicError, MusicFeatures, music_features, tempo_prior

WARM_UP_S = 2.0  # librosa's beat tracker drops weak beats at the very start ("trim")
BEAT_TOLERANCE = 2  # frames


@pytest.fixture(scope="module")
def house_track(tmp_path_factory):
    """12 s of house at 120 BPM, named with the AIST id mHO2 (prior 110 + 5 * 2 = 120 BPM)."""
    return synth_track(tmp_path_factory.mktemp("music") / "mHO2.wav", bpm=120, genre="HO",
                       seconds=12, seed=7)


@pytest.fixture(scope="module")
def house_features(house_track, tmp_path_factory):
    # Module-scoped, so it runs before conftest's per-test cache directory exists: pass one.
    return music_features(house_track.path, cache_dir=tmp_path_factory.mktemp("cache"))


# --- the feature itself ---------------------------------------------------------------------

def _aist_recipe(y, start_bpm):
    """The 35 features as the paper's recipe computes them: librosa called directly on ``y``, each
    function from the signal (no spectrogram shared between them)."""
    n = len(y) // HOP + 1
    envelope = librosa.onset.onset_strength(y=y, sr=SR, hop_length=HOP)
    mfcc = librosa.feature.mfcc(y=y, sr=SR, n_mfcc=20, hop_length=HOP)
    chroma = librosa.feature.chroma_cens(y=y, sr=SR, hop_length=HOP, n_chroma=12)
    peaks = librosa.onset.onset_detect(onset_envelope=envelope, sr=SR, hop_length=HOP)
    _, beats = librosa.beat.beat_track(onset_envelope=envelope, sr=SR, hop_length=HOP,
                                       start_bpm=start_bpm, tightness=100)
    features = np.zeros((n, N_FEATURES), dtype=np.float32)
    features[:, 0] = envelope[:n]
    features[:, 1:21] = mfcc[:, :n].T
    features[:, 21:33] = chroma[:, :n].T
    features[peaks[peaks < n], 33] = 1.0
    features[beats[beats < n], 34] = 1.0
    return features


def test_columns_are_the_aist_recipe_in_order(house_track, house_features):
    y, sr = sf.read(house_track.path, dtype="float32")
    assert sr == SR
    expected = _aist_recipe(y, 120.0)
    f = house_features.features
    assert f.shape == (12 * FPS + 1, N_FEATURES) and f.dtype == np.float32
    np.testing.assert_array_equal(f, expected)
    assert set(np.unique(f[:, 33:35])) <= {0.0, 1.0}
    np.testing.assert_array_equal(house_features.peaks, np.flatnonzero(expected[:, 33]))
    np.testing.assert_array_equal(house_features.beats, np.flatnonzero(expected[:, 34]))
    assert house_features.bpm == 120.0 and house_features.fps == 60.0
    assert house_features.source == str(house_track.path)


def test_beats_are_int64_frames_and_features_finite(house_features):
    assert house_features.beats.dtype == np.int64 and house_features.peaks.dtype == np.int64
    assert np.isfinite(house_features.features).all()


def test_length_follows_the_resampled_audio():
    # 2.5 s at 44.1 kHz: resampled to 30720 Hz that is 76800 samples, so 76800 // 512 + 1 = 151.
    rng = np.random.default_rng(0)
    y = (0.1 * rng.standard_normal(int(2.5 * 44100))).astype(np.float32)
    assert music_features(y, sr=44100).features.shape == (151, N_FEATURES)
    # An odd length at the native rate: 40000 // 512 + 1 = 79.
    short = music_features(y[:40000], sr=SR).features
    assert short.shape == (79, N_FEATURES) and np.isfinite(short).all()


def test_quiet_passages_give_finite_features():
    # A tone then three seconds of digital silence: the log-spectral features must stay finite.
    t = np.arange(2 * SR) / SR
    y = np.concatenate([0.3 * np.sin(2 * np.pi * 220 * t), np.zeros(3 * SR)])
    features = music_features(y, sr=SR).features
    assert np.isfinite(features).all()


@pytest.mark.parametrize("bpm, genre", [(90, "MH"), (120, "HO"), (140, "KR")])
@pytest.mark.parametrize("told_tempo", [True, False], ids=["with-bpm", "estimated"])  # estimated: dance.beats
def test_beat_column_finds_the_true_beats(tmp_path, bpm, genre, told_tempo):
    track = synth_track(tmp_path / "song.wav", bpm=bpm, genre=genre, seconds=20, seed=3)
    mf = music_features(track.path, bpm=bpm if told_tempo else None)
    detected = np.flatnonzero(mf.features[:, 34])
    truth = np.round(track.beat_times * FPS)  # the frame each true beat falls in
    # Scored after the warm-up, in which librosa's tracker trims weak leading beats.
    detected = detected[detected >= WARM_UP_S * FPS]
    truth = truth[truth >= WARM_UP_S * FPS]
    near_truth = np.array([np.abs(truth - d).min() <= BEAT_TOLERANCE for d in detected])
    found = np.array([np.abs(detected - b).min() <= BEAT_TOLERANCE for b in truth])
    assert near_truth.mean() >= 0.9, f"{1 - near_truth.mean():.0%} of detected beats are off"
    assert found.mean() >= 0.9, f"only {found.mean():.0%} of the true beats were found"
    if told_tempo:
        assert mf.bpm == bpm
    else:
        assert mf.bpm == pytest.approx(bpm, rel=0.03)


@pytest.mark.parametrize("name, bpm, start_bpm", [("mHO2.wav", None, 120.0), ("song.wav", 104.0, 104.0)],
                         ids=["aist-prior", "given-bpm"])
def test_with_a_tempo_the_features_are_the_aist_recipe_bit_for_bit(tmp_path, name, bpm, start_bpm):
    track = synth_track(tmp_path / name, bpm=118, genre="LO", seconds=10, seed=4)
    y, _ = sf.read(track.path, dtype="float32")
    mf = music_features(track.path, bpm=bpm)
    np.testing.assert_array_equal(mf.features, _aist_recipe(y, start_bpm))
    assert mf.bpm == start_bpm and not mf.tempo_varies


def test_without_a_tempo_the_beats_and_bpm_are_the_trackers(tmp_path):
    track = synth_track(tmp_path / "song_03.wav", bpm=126, genre="PO", seconds=12, seed=5)
    y, _ = sf.read(track.path, dtype="float32")
    tracked = dance.beats.track_beats(y, SR)
    mf = music_features(track.path)
    expected = np.unique(np.round(tracked.beats * FPS).astype(np.int64))
    np.testing.assert_array_equal(mf.beats, expected)
    np.testing.assert_array_equal(np.flatnonzero(mf.features[:, 34]), expected)
    assert mf.bpm == tracked.tempo == pytest.approx(126, rel=0.04)
    # Only column 34 left the recipe: every other column is the AIST++ feature.
    np.testing.assert_array_equal(mf.features[:, :34], _aist_recipe(y, 120.0)[:, :34])


def test_a_tempo_change_is_reported_and_survives_the_cache(tmp_path):
    # 20 s at 100 BPM, then 20 s at 110 BPM: a 10 % change in the middle of the song.
    parts = [synth_track(tmp_path / f"part{i}.wav", bpm=bpm, genre="PO", seconds=20, seed=6)
             for i, bpm in enumerate((100, 110))]
    y = np.concatenate([sf.read(part.path, dtype="float32")[0] for part in parts])
    with pytest.warns(UserWarning, match=r"local tempo varies by \d+% .*beats follow it"):
        mf = music_features(y, sr=SR, cache_dir=tmp_path / "cache")
    assert mf.tempo_varies
    truth = np.concatenate([parts[0].beat_times, 20.0 + parts[1].beat_times])
    detected = mf.beats / FPS
    late = truth[truth > 25.0]  # well after the change
    assert np.mean([np.abs(detected - b).min() <= BEAT_TOLERANCE / FPS for b in late]) >= 0.9
    assert music_features(y, sr=SR, cache_dir=tmp_path / "cache").tempo_varies  # from the cache


def test_files_saved_before_tempo_varies_load_as_steady(tmp_path, house_features):
    old = tmp_path / "old.npz"
    np.savez(old, features=house_features.features, beats=house_features.beats,
             peaks=house_features.peaks, bpm=120.0, fps=60.0, source="x",
             feature_version=FEATURE_VERSION)
    assert MusicFeatures.load(old).tempo_varies is False


# --- tempo prior ----------------------------------------------------------------------------

@pytest.mark.parametrize("name, prior", [
    ("mBR0.wav", 80.0), ("mBR5.wav", 130.0), ("mJB3.mp3", 110.0), ("mKR1", 90.0),
    ("mHO0.wav", 110.0), ("mHO5.wav", 135.0),
    ("/data/aist/music/mLH4.wav", 120.0),
    ("gWA_sBM_c01_d26_mWA2_ch03.mp4", 100.0),
    ("song.wav", None), ("mXX0.wav", None), ("mBR.wav", None), ("drumBR0.wav", None),
    ("mBR12.wav", None),
])
def test_tempo_prior_from_aist_music_ids(name, prior):
    assert tempo_prior(name) == prior


def test_the_name_prior_and_an_explicit_bpm_reach_the_beat_tracker(tmp_path, monkeypatch):
    seen = []
    real_beat_track = librosa.beat.beat_track

    def spy(**kwargs):
        seen.append((kwargs["start_bpm"], kwargs["tightness"]))
        return real_beat_track(**kwargs)

    monkeypatch.setattr(dance.music.librosa.beat, "beat_track", spy)
    track = synth_track(tmp_path / "mBR3.wav", bpm=110, genre="BR", seconds=4, seed=1)
    assert music_features(track.path).bpm == 110.0  # prior 80 + 10 * 3
    assert music_features(track.path, bpm=96).bpm == 96.0  # explicit wins
    assert seen == [(110.0, 100), (96.0, 100)]


# --- save / load ----------------------------------------------------------------------------

def test_save_load_round_trip(tmp_path, house_features):
    path = tmp_path / "sub" / "mHO2.npz"
    house_features.save(path)
    loaded = MusicFeatures.load(path)
    np.testing.assert_array_equal(loaded.features, house_features.features)
    np.testing.assert_array_equal(loaded.beats, house_features.beats)
    np.testing.assert_array_equal(loaded.peaks, house_features.peaks)
    assert (loaded.bpm, loaded.fps, loaded.source) == (120.0, 60.0, house_features.source)
    assert [p.name for p in path.parent.iterdir()] == ["mHO2.npz"]  # no temporary left behind


def test_load_rejects_other_versions_and_non_feature_files(tmp_path, house_features):
    old = tmp_path / "old.npz"
    np.savez(old, features=house_features.features, beats=house_features.beats,
             peaks=house_features.peaks, bpm=120.0, fps=60.0, source="x",
             feature_version="aist35-v0")
    with pytest.raises(MusicError, match=r"old\.npz.*version 'aist35-v0'"):
        MusicFeatures.load(old)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(MusicError, match=r"junk\.npz.*not a readable music feature file"):
        MusicFeatures.load(junk)
    half = tmp_path / "half.npz"
    house_features.save(half)
    half.write_bytes(half.read_bytes()[: half.stat().st_size // 2])  # an interrupted copy
    with pytest.raises(MusicError, match=r"half\.npz.*not a readable music feature file"):
        MusicFeatures.load(half)


# --- cache ----------------------------------------------------------------------------------

def _fail_if_called(*args, **kwargs):
    raise AssertionError("features were recomputed instead of read from the cache")


def test_cache_hit_returns_identical_features_without_recomputing(tmp_path, monkeypatch):
    track = synth_track(tmp_path / "a.wav", bpm=100, genre="PO", seconds=3, seed=2)
    first = music_features(track.path, cache_dir=tmp_path / "cache")
    assert len(list((tmp_path / "cache" / "music").glob("*.npz"))) == 1

    monkeypatch.setattr(dance.music, "_compute_features", _fail_if_called)
    copy = tmp_path / "renamed.wav"
    copy.write_bytes(track.path.read_bytes())  # same content under another name
    for audio in (track.path, copy):
        again = music_features(audio, cache_dir=tmp_path / "cache")
        np.testing.assert_array_equal(again.features, first.features)
        np.testing.assert_array_equal(again.beats, first.beats)
        assert again.bpm == first.bpm
        assert again.source == str(audio)
    # Another tempo is another analysis, so it misses the cache.
    with pytest.raises(AssertionError, match="recomputed"):
        music_features(track.path, bpm=150, cache_dir=tmp_path / "cache")


def test_the_tracker_version_keys_the_cache_of_songs_without_a_tempo(monkeypatch):
    content = "0" * 64
    before = {bpm: dance.music._cache_key(content, bpm) for bpm in (None, 120.0)}
    monkeypatch.setattr(dance.beats, "TRACKER_VERSION", "beats-v0-test")
    assert dance.music._cache_key(content, None) != before[None]
    # AIST music keeps its cache: its column 34 does not come from the tracker.
    assert dance.music._cache_key(content, 120.0) == before[120.0]


def test_features_of_another_tracker_version_are_recomputed(tmp_path, monkeypatch):
    y = 0.1 * np.random.default_rng(3).standard_normal(SR * 3)
    music_features(y, sr=SR, cache_dir=tmp_path)
    monkeypatch.setattr(dance.beats, "TRACKER_VERSION", "beats-v0-test")
    monkeypatch.setattr(dance.music, "_compute_features", _fail_if_called)
    with pytest.raises(AssertionError, match="recomputed"):
        music_features(y, sr=SR, cache_dir=tmp_path)


def test_cache_defaults_to_the_environment_directory(tmp_path, monkeypatch):
    monkeypatch.setenv("FLOWDANCE_CACHE_DIR", str(tmp_path / "env-cache"))
    y = 0.1 * np.random.default_rng(1).standard_normal(SR * 2)
    first = music_features(y, sr=SR)
    assert len(list((tmp_path / "env-cache" / "music").glob("*.npz"))) == 1
    monkeypatch.setattr(dance.music, "_compute_features", _fail_if_called)
    np.testing.assert_array_equal(music_features(y, sr=SR).features, first.features)
    with pytest.raises(AssertionError, match="recomputed"):
        music_features(y, sr=SR // 2)  # the same samples at another rate are other audio


def test_a_broken_cache_entry_is_recomputed(tmp_path):
    y = 0.1 * np.random.default_rng(2).standard_normal(SR * 2)
    first = music_features(y, sr=SR, cache_dir=tmp_path)
    (entry,) = (tmp_path / "music").glob("*.npz")
    entry.write_bytes(b"truncated")
    with pytest.warns(UserWarning, match="broken cache entry"):
        again = music_features(y, sr=SR, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.features, first.features)
    assert MusicFeatures.load(entry).features.shape == first.features.shape  # rewritten


# --- other formats --------------------------------------------------------------------------

@pytest.mark.parametrize("suffix, rate", [(".flac", SR), (".ogg", SR), (".mp3", 32000)])
def test_flac_ogg_and_mp3_files_are_read(tmp_path, house_track, house_features, suffix, rate):
    y, sr = sf.read(house_track.path, dtype="float32")
    if rate != sr:  # MP3 has no 30720 Hz mode
        y = librosa.resample(y, orig_sr=sr, target_sr=rate)
    path = tmp_path / f"mHO2{suffix}"
    sf.write(path, y, rate)
    assert sf.info(path).format == {".flac": "FLAC", ".ogg": "OGG", ".mp3": "MP3"}[suffix]
    mf = music_features(path)
    # Lossy codecs and the resampling round trip change samples, not the music: same length
    # (within the codec's padding) and the same beats within a frame.
    assert abs(mf.features.shape[0] - house_features.features.shape[0]) <= 2
    assert mf.bpm == 120.0
    for beat in house_features.beats:
        assert np.abs(mf.beats - beat).min() <= 1


# --- bad input ------------------------------------------------------------------------------

def _write(path, samples, rate=SR):
    sf.write(path, np.asarray(samples, dtype=np.float32), rate)
    return path


def test_missing_file(tmp_path):
    with pytest.raises(MusicError, match=r"nothere\.wav: no such audio file"):
        music_features(tmp_path / "nothere.wav")


def test_unreadable_file(tmp_path):
    path = tmp_path / "noise.mp3"
    path.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(MusicError, match=r"noise\.mp3: cannot decode audio"):
        music_features(path)


def test_corrupt_file_with_a_broken_header(tmp_path, house_track):
    path = tmp_path / "cut.wav"
    path.write_bytes(house_track.path.read_bytes()[:20])  # the RIFF header, cut mid-way
    with pytest.raises(MusicError, match=r"cut\.wav: cannot decode audio"):
        music_features(path)


def test_directory_instead_of_a_file(tmp_path):
    (tmp_path / "album.wav").mkdir()
    with pytest.raises(MusicError, match=r"album\.wav: no such audio file"):
        music_features(tmp_path / "album.wav")


def test_empty_audio(tmp_path):
    with pytest.raises(MusicError, match=r"empty\.wav: empty audio"):
        music_features(_write(tmp_path / "empty.wav", []))
    with pytest.raises(MusicError, match=r"audio array: empty audio"):
        music_features(np.zeros(0), sr=SR)


def test_silent_audio(tmp_path):
    with pytest.raises(MusicError, match=r"quiet\.wav: audio is silent"):
        music_features(_write(tmp_path / "quiet.wav", np.zeros(2 * SR)))
    with pytest.raises(MusicError, match=r"audio array: audio is silent"):
        music_features(np.full(2 * SR, 1e-6), sr=SR)


def test_audio_shorter_than_a_second(tmp_path):
    blip = 0.5 * np.sin(np.arange(SR // 2) * 0.05)
    with pytest.raises(MusicError, match=r"blip\.wav: audio is too short \(0\.50 s"):
        music_features(_write(tmp_path / "blip.wav", blip))
    with pytest.raises(MusicError, match=r"audio array: audio is too short"):
        music_features(np.ones(22049), sr=22050)


def test_array_that_is_not_mono():
    with pytest.raises(MusicError, match=r"audio array: must be 1-D mono samples, got shape "
                                         r"\(2, 40000\)"):
        music_features(0.1 * np.ones((2, 40000)), sr=SR)


def test_array_without_sample_rate():
    with pytest.raises(MusicError, match="audio array: the sample rate is missing"):
        music_features(0.1 * np.ones(40000))
    with pytest.raises(MusicError, match="sr must be a positive whole number"):
        music_features(0.1 * np.ones(40000), sr=-5)


def test_array_with_nan():
    y = 0.1 * np.ones(40000)
    y[100] = np.nan
    with pytest.raises(MusicError, match="audio array: audio contains NaN or Inf"):
        music_features(y, sr=SR)


def test_bad_bpm():
    with pytest.raises(MusicError, match="bpm must be a positive number"):
        music_features(0.1 * np.ones(40000), sr=SR, bpm=0)
    with pytest.raises(MusicError, match="bpm must be a positive number, got 'fast'"):
        music_features(0.1 * np.ones(40000), sr=SR, bpm="fast")


def test_music_error_is_a_value_error():
    assert issubclass(MusicError, ValueError)
    assert FEATURE_VERSION == "aist35-v1"


def test_warm_up_runs_both_beat_paths_and_the_resampler_and_caches_nothing(tmp_path, monkeypatch):
    import dance.music as music

    monkeypatch.setenv("FLOWDANCE_CACHE_DIR", str(tmp_path / "cache"))
    calls = []
    for owner, name in ((music.librosa.beat, "beat_track"), (music.beat_tracking, "track_beats_mel"), (music, "_resampled")):
        real = getattr(owner, name)
        monkeypatch.setattr(owner, name, lambda *a, _real=real, _name=name, **k: calls.append(_name) or _real(*a, **k))
    music.warm_up()
    assert sorted(calls) == ["_resampled", "beat_track", "track_beats_mel"]
    assert not (tmp_path / "cache").exists()
