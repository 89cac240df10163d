"""Songs as users bring them: any common format, mono or stereo, any sample rate."""

import subprocess

import imageio_ffmpeg
import numpy as np
import pytest
import soundfile as sf

from dance.music import SR, MusicError, music_features, read_audio


@pytest.fixture(scope="module")
def clicks(tmp_path_factory):
    """4 s of clicks every 0.5 s at 44.1 kHz, stereo, the right channel at half the level."""
    sr = 44100
    y = np.zeros(4 * sr, np.float32)
    for t in np.arange(0.25, 4.0, 0.5):
        i = int(t * sr)
        y[i : i + 400] = np.sin(np.arange(400) * 0.3) * np.exp(-np.arange(400) / 80)
    return tmp_path_factory.mktemp("songs"), np.stack([y, 0.5 * y], axis=1), sr


@pytest.mark.parametrize("suffix", [".wav", ".flac", ".ogg", ".mp3", ".m4a"])
def test_every_format_decodes_to_the_same_song(clicks, suffix):
    folder, stereo, sr = clicks
    path = folder / f"clicks{suffix}"
    if suffix == ".m4a":  # libsndfile has no AAC: written, and read back, by ffmpeg
        sf.write(folder / "source.wav", stereo, sr)
        subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-y", "-i", str(folder / "source.wav"), "-c:a", "aac", str(path)], check=True)
    else:
        sf.write(path, stereo, sr)
    samples, rate = read_audio(path)
    assert samples.ndim == 1 and rate in (sr, SR)
    # Mixed to mono: the mean of the channels, 0.75 of the left one. Lossy codecs pad the start, so
    # compare where the clicks are by their energy in 10 ms bins.
    expected = 0.75 * stereo[:, 0]
    energy = lambda y, r: np.add.reduceat(y**2, np.arange(0, len(y) - r // 100, r // 100))[: 4 * 100 - 1]
    got, want = energy(samples, rate), energy(expected, sr)
    assert np.corrcoef(got, want)[0, 1] > 0.9
    assert abs(float(np.abs(samples).max()) - 0.75 * float(np.abs(stereo).max())) < 0.1
    features = music_features(path)
    assert abs(len(features.features) - (4 * SR) // 512) <= 8


def test_a_file_nothing_can_decode_names_itself(tmp_path):
    path = tmp_path / "song.m4a"
    path.write_bytes(b"\x00not audio" * 100)
    with pytest.raises(MusicError, match="song.m4a: cannot decode audio"):
        read_audio(path)
