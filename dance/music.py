"""Audio loading and the 35-d AIST++ music feature at 60 FPS.

Columns of ``MusicFeatures.features`` (the FACT / AIST++ recipe, sr 30720 and hop 512):
  0       onset strength envelope
  1-20    MFCC (20)
  21-32   chroma CENS (12)
  33      one-hot onset peaks (onset_detect on the envelope of column 0)
  34      one-hot beats: with a tempo (the AIST prior of the file name, or ``bpm=``) beat_track on
          that envelope, start_bpm = the tempo, tightness 100; without one ``dance.beats``'
          tracker, whose tempo is also ``MusicFeatures.bpm``
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import tempfile
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import librosa
import numpy as np
import soundfile as sf

from dance import beats as beat_tracking

SR = 30720
HOP = 512
FPS = 60
N_FEATURES = 35
FEATURE_VERSION = "aist35-v1"
AUDIO_SUFFIXES = (".wav", ".mp3", ".flac", ".ogg", ".m4a")
"""File suffixes read as audio where a folder of songs is given."""

N_MFCC = 20
N_CHROMA = 12
TIGHTNESS = 100
MIN_SECONDS = 1.0
# Below -80 dBFS peak nothing is audible and the onset envelope is numerical noise.
SILENCE_PEAK = 1e-4

_AIST_GENRES = ("BR", "PO", "LO", "MH", "LH", "HO", "WA", "KR", "JS", "JB")
_AIST_MUSIC_ID = re.compile(r"(?:^|[_.\-])m(" + "|".join(_AIST_GENRES) + r")(\d)(?=$|[_.\-])")


class MusicError(ValueError):
    """Bad audio; the message names the file (or "audio array") and the reason."""


@dataclass
class MusicFeatures:
    """The music of one track at 60 FPS.

    features: (T, 35) float32, columns as in the module docstring.
    beats: (B,) int64 frame indices of the beats (column 34).
    peaks: (P,) int64 frame indices of the onset peaks (column 33).
    bpm: the tempo used for note lengths (the prior or given BPM, else the tracker's estimate;
        0.0 when no tempo could be found).
    tempo_varies: the tracker found the local tempo changing by more than
        ``dance.beats.TEMPO_CHANGE`` (its beats follow the change; ``bpm`` is the global tempo).
        Always False with a prior or given BPM.
    """

    features: np.ndarray
    beats: np.ndarray
    peaks: np.ndarray
    bpm: float
    fps: float = float(FPS)
    source: str = ""
    tempo_varies: bool = False

    def __post_init__(self) -> None:
        self.features = np.asarray(self.features, dtype=np.float32)
        self.beats = np.asarray(self.beats, dtype=np.int64).reshape(-1)
        self.peaks = np.asarray(self.peaks, dtype=np.int64).reshape(-1)
        self.bpm = float(self.bpm)
        self.fps = float(self.fps)
        self.tempo_varies = bool(self.tempo_varies)
        if self.features.ndim != 2 or self.features.shape[1] != N_FEATURES:
            raise MusicError(f"{self.source or 'features'}: expected features of shape (T, "
                             f"{N_FEATURES}), got {self.features.shape}")

    def save(self, path: str | os.PathLike) -> None:
        """Write to ``path`` as .npz (atomically: readers never see a half-written file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, features=self.features, beats=self.beats, peaks=self.peaks,
                         bpm=np.float64(self.bpm), fps=np.float64(self.fps),
                         source=np.str_(self.source), feature_version=np.str_(FEATURE_VERSION),
                         tempo_varies=np.bool_(self.tempo_varies))
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    @classmethod
    def load(cls, path: str | os.PathLike) -> MusicFeatures:
        """Read a file written by ``save``. Raises MusicError if it is unreadable or of another
        feature version."""
        try:
            with np.load(path, allow_pickle=False) as z:
                version = str(z["feature_version"])
                if version != FEATURE_VERSION:
                    raise MusicError(f"{path}: music features of version {version!r}; this code "
                                     f"reads {FEATURE_VERSION!r} (recompute them)")
                # Files saved before the tracker existed have no tempo_varies.
                varies = bool(z["tempo_varies"]) if "tempo_varies" in z.files else False
                return cls(features=z["features"], beats=z["beats"], peaks=z["peaks"],
                           bpm=float(z["bpm"]), fps=float(z["fps"]), source=str(z["source"]),
                           tempo_varies=varies)
        except MusicError:
            raise
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise MusicError(f"{path}: not a readable music feature file ({e})") from e


def tempo_prior(name: str | os.PathLike) -> float | None:
    """The AIST prior BPM for a music id in a file name, or None.

    ``m{GG}{k}`` (``mBR0.wav``, ``gBR_sBM_c01_d04_mBR2_ch01.mp4``) gives 80 + 10k BPM, except
    House ``mHO{k}``: 110 + 5k.
    """
    match = _AIST_MUSIC_ID.search(Path(name).name)
    if match is None:
        return None
    genre, k = match.group(1), int(match.group(2))
    return float(110 + 5 * k) if genre == "HO" else float(80 + 10 * k)


def cache_root(cache_dir: str | os.PathLike | None = None) -> Path:
    """Where cached features live: ``cache_dir``, else $FLOWDANCE_CACHE_DIR, else
    ~/.cache/flowdance."""
    if cache_dir is not None:
        return Path(cache_dir)
    return Path(os.environ.get("FLOWDANCE_CACHE_DIR") or Path.home() / ".cache" / "flowdance")


def music_features(audio: str | os.PathLike | np.ndarray, sr: int | None = None,
                   bpm: float | None = None,
                   cache_dir: str | os.PathLike | None = None) -> MusicFeatures:
    """The 35-d feature of ``audio`` at 60 FPS, cached on disk by content.

    audio: a path (wav, flac, ogg, mp3; its own sample rate is used) or a 1-D array of samples
        at ``sr`` Hz. Either is resampled to 30720 Hz and mixed to mono. For a path, an AIST
        music id in its name sets the tempo prior.
    bpm: a known tempo; overrides the prior. With neither, ``dance.beats`` tracks the beats and
        the tempo (column 34, ``bpm``, ``tempo_varies``).
    Returns features (T, 35) with T = len(y) // 512 + 1, y the audio at 30720 Hz.
    Raises MusicError (missing, unreadable or corrupt file; empty, silent, non-finite or
    shorter-than-1-s audio; an array that is not 1-D or comes without ``sr``).
    """
    if bpm is not None and not (isinstance(bpm, (int, float, np.number)) and np.isfinite(bpm)
                                and bpm > 0):
        raise MusicError(f"bpm must be a positive number, got {bpm!r}")
    if isinstance(audio, (str, os.PathLike)):
        path = Path(audio)
        if not path.is_file():
            raise MusicError(f"{path}: no such audio file")
        source = str(path)
        start_bpm = float(bpm) if bpm is not None else tempo_prior(path)
        content = _file_digest(path)

        def decoded() -> np.ndarray:
            return _resampled(*read_audio(path), source)
    else:
        source = "audio array"
        start_bpm = float(bpm) if bpm is not None else None
        samples, rate = _checked_array(audio, sr)
        content = hashlib.sha256(samples.tobytes() + f"|sr={rate}".encode()).hexdigest()

        def decoded() -> np.ndarray:
            return _resampled(samples, rate, source)

    key = _cache_key(content, start_bpm)
    cache_file = cache_root(cache_dir) / "music" / f"{key}.npz"
    if cache_file.is_file():
        try:
            cached = MusicFeatures.load(cache_file)
            cached.source = source
            return cached
        except MusicError as e:
            warnings.warn(f"ignoring a broken cache entry, recomputing: {e}")

    # A cache hit above skips decoding, so a long song is read and analysed only once.
    result = _compute_features(decoded(), start_bpm)
    result.source = source
    if not np.isfinite(result.features).all():
        # librosa gives none for finite, non-silent input; if it ever does, fail before caching.
        raise MusicError(f"{source}: the music features came out with NaN or Inf")
    try:
        result.save(cache_file)
    except OSError as e:
        warnings.warn(f"could not write the music feature cache {cache_file}: {e}")
    return result


def _compute_features(y: np.ndarray, start_bpm: float | None) -> MusicFeatures:
    """Features of mono audio ``y`` (N,) at SR. start_bpm None: track the beats and tempo."""
    n_frames = y.size // HOP + 1
    # One mel spectrogram serves the envelope, the MFCC and the tracker: librosa's
    # onset_strength(y=...) and mfcc(y=...) compute this same one internally (fmax sr / 2,
    # n_fft 2048, Slaney norm), so passing it is bit for bit the same and saves two.
    mel = librosa.feature.melspectrogram(y=y, sr=SR, hop_length=HOP)
    mel_db = librosa.power_to_db(mel)
    envelope = librosa.onset.onset_strength(S=mel_db, sr=SR, hop_length=HOP)
    mfcc = librosa.feature.mfcc(S=mel_db, sr=SR, n_mfcc=N_MFCC, hop_length=HOP)
    with warnings.catch_warnings():
        # On clips under ~2 s the CQT's lowest octaves, downsampled, are shorter than their FFT;
        # librosa pads them and says so. The chroma is still defined, so this is only noise.
        warnings.filterwarnings("ignore", message=r"n_fft=\d+ is too large", category=UserWarning)
        chroma = librosa.feature.chroma_cens(y=y, sr=SR, hop_length=HOP, n_chroma=N_CHROMA)
    peaks = librosa.onset.onset_detect(onset_envelope=envelope, sr=SR, hop_length=HOP)
    tempo_varies = False
    if start_bpm is not None:
        # The AIST++ recipe, kept as the paper ran it: features of AIST music stay comparable.
        _, beats = librosa.beat.beat_track(onset_envelope=envelope, sr=SR, hop_length=HOP,
                                           start_bpm=start_bpm, tightness=TIGHTNESS)
        used_bpm = start_bpm
    else:
        tracked = beat_tracking.track_beats_mel(mel, SR, HOP)
        beats = np.unique(np.round(tracked.beats * FPS).astype(np.int64))
        used_bpm = tracked.tempo
        tempo_varies = tracked.tempo_varies
        if tempo_varies:
            warnings.warn(f"the local tempo varies by {tracked.tempo_spread:.0%} "
                          f"({tracked.tempo_curve.min():.0f}-{tracked.tempo_curve.max():.0f} "
                          f"BPM); the beats follow it, bpm is the global {tracked.tempo:.1f}")
    peaks = peaks[(peaks >= 0) & (peaks < n_frames)].astype(np.int64)
    beats = beats[(beats >= 0) & (beats < n_frames)].astype(np.int64)

    features = np.zeros((n_frames, N_FEATURES), dtype=np.float32)
    features[:, 0] = _fit_length(envelope[None, :], n_frames)[0]
    features[:, 1:1 + N_MFCC] = _fit_length(mfcc, n_frames).T
    features[:, 1 + N_MFCC:1 + N_MFCC + N_CHROMA] = _fit_length(chroma, n_frames).T
    features[peaks, 33] = 1.0
    features[beats, 34] = 1.0
    return MusicFeatures(features=features, beats=beats, peaks=peaks, bpm=used_bpm, fps=float(FPS),
                         tempo_varies=tempo_varies)


def warm_up() -> None:
    """Run every path of `music_features` once on 3 s of clicks, caching nothing.

    librosa's numba functions compile on first use (~10-20 s on 2 cores with no numba cache, as
    in a fresh container), so a service calls this before it says it is ready: otherwise its
    first track upload takes that long and a client's request times out.
    """
    rate = 44100  # not SR: the resampler compiles too
    t = np.arange(3 * rate) / rate
    clicks = (np.sin(2 * np.pi * 880 * t) * ((t % 0.5) < 0.02)).astype(np.float32)
    y = _resampled(clicks, rate, "warm-up clicks")
    _compute_features(y, None)
    _compute_features(y, 120.0)


def _fit_length(frames: np.ndarray, n: int) -> np.ndarray:
    """(C, n): cut or edge-pad (C, T') to n frames; CQT-based chroma can differ by a frame."""
    if frames.shape[1] >= n:
        return frames[:, :n]
    return np.pad(frames, ((0, 0), (0, n - frames.shape[1])), mode="edge")


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    except OSError as e:
        raise MusicError(f"{path}: cannot read the file ({e.strerror or e})") from e
    return digest.hexdigest()


def _cache_key(content: str, start_bpm: float | None) -> str:
    params = {"content": content, "feature_version": FEATURE_VERSION, "sr": SR, "hop": HOP,
              "start_bpm": start_bpm, "tightness": TIGHTNESS, "librosa": librosa.__version__}
    if start_bpm is None:
        # Column 34 and the bpm of music without a tempo come from dance.beats: a new tracker
        # version recomputes them. Keys of AIST music (with a prior) stay as they were.
        params["tracker"] = beat_tracking.TRACKER_VERSION
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:32]


def read_audio(path: str | os.PathLike, max_seconds: float | None = None) -> tuple[np.ndarray, int]:
    """Decode ``path`` (its first ``max_seconds`` only, when given) to mono float32 ``(N,)`` and its
    sample rate: libsndfile (wav, flac, ogg, mp3), else ffmpeg (m4a/AAC and whatever else it reads,
    at `SR`). Raises MusicError when neither can."""
    path = Path(path)
    try:
        with sf.SoundFile(str(path)) as sound:
            frames = -1 if max_seconds is None else int(round(max_seconds * sound.samplerate))
            data = sound.read(frames, dtype="float32", always_2d=True)
            return data.mean(axis=1), int(sound.samplerate)
    except (sf.LibsndfileError, RuntimeError, OSError) as e:
        error = e
    decoded = ffmpeg_decode(path, max_seconds=max_seconds)
    if decoded is None:
        raise MusicError(f"{path}: cannot decode audio (unreadable or corrupt; wav, flac, ogg, mp3 and what "
                         f"ffmpeg reads, such as m4a, are supported): {error}") from error
    return decoded, SR


def ffmpeg_decode(path: str | os.PathLike, max_seconds: float | None = None) -> np.ndarray | None:
    """Mono float32 samples ``(N,)`` at SR from imageio-ffmpeg's binary, at most ``max_seconds`` of
    them (ffmpeg stops decoding there), or None when it cannot read ``path``."""
    import imageio_ffmpeg

    # Two channels averaged here, as libsndfile's files are: ffmpeg's own mono downmix weighs each
    # channel by 0.707, not 0.5. (A mono file comes out as two equal channels.)
    limit = ["-t", f"{max_seconds:.3f}"] if max_seconds is not None else []
    command = [imageio_ffmpeg.get_ffmpeg_exe(), "-nostdin", "-v", "error", "-i", str(path), *limit, "-f", "f32le", "-ac", "2", "-ar", str(SR), "-"]
    try:
        result = subprocess.run(command, capture_output=True, check=False)
    except OSError:
        return None
    if result.returncode != 0 or not result.stdout:
        return None
    stereo = np.frombuffer(result.stdout, dtype=np.float32)
    return stereo[: len(stereo) // 2 * 2].reshape(-1, 2).mean(axis=1)


def _checked_array(audio: object, sr: float | None) -> tuple[np.ndarray, int]:
    """(N,) float32 samples and the integer sample rate of an array input."""
    if sr is None:
        raise MusicError("audio array: the sample rate is missing; pass sr=")
    if not (isinstance(sr, (int, float, np.integer, np.floating)) and sr > 0
            and float(sr).is_integer()):
        raise MusicError(f"audio array: sr must be a positive whole number of Hz, got {sr!r}")
    try:
        samples = np.asarray(audio, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise MusicError(f"audio array: not an array of numbers ({e})") from e
    if samples.ndim != 1:
        raise MusicError(f"audio array: must be 1-D mono samples, got shape {samples.shape}")
    return np.ascontiguousarray(samples), int(sr)


def _resampled(y: np.ndarray, sr: int, source: str) -> np.ndarray:
    """Check decoded audio (N,) at ``sr`` and bring it to SR."""
    if y.size == 0:
        raise MusicError(f"{source}: empty audio (no samples)")
    if not np.isfinite(y).all():
        raise MusicError(f"{source}: audio contains NaN or Inf samples")
    seconds = y.size / sr
    if seconds < MIN_SECONDS:
        raise MusicError(f"{source}: audio is too short ({seconds:.2f} s; at least "
                         f"{MIN_SECONDS:g} s needed)")
    peak = float(np.abs(y).max())
    if peak < SILENCE_PEAK:
        raise MusicError(f"{source}: audio is silent (peak amplitude {peak:.1e})")
    if sr != SR:
        y = librosa.resample(y, orig_sr=sr, target_sr=SR)
    return np.ascontiguousarray(y, dtype=np.float32)
