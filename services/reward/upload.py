"""An uploaded track, checked before it costs anything: its file name and the length and sample
rate of its audio, read from the header and bounded while decoding."""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf

from dance.music import SR, ffmpeg_decode
from services.common.errors import ApiError

MAX_FILENAME_BYTES = 255
# Below telephone quality there is no music to find beats in; above this no real recording goes.
MIN_SAMPLE_RATE = 4000
MAX_SAMPLE_RATE = 384000
MAX_CHANNELS = 32
BLOCK_FRAMES = 1 << 16


def safe_filename(filename: str) -> str:
    """The base name of an upload's file name (folders dropped); 422 when nothing usable is left.
    The name only picks the decoder and the AIST tempo prior, so it never becomes a path."""
    name = filename.replace("\\", "/").rsplit("/", 1)[-1].strip()
    if name in ("", ".", ".."):
        raise ApiError(422, f"filename {filename[:100]!r} has no file name in it; give one such as 'song.wav'")
    if "\x00" in name or any(ord(c) < 32 for c in name):
        raise ApiError(422, "filename holds control characters (e.g. NUL); give a plain name such as 'song.wav'")
    try:
        encoded = name.encode("utf-8")
    except UnicodeEncodeError:
        raise ApiError(422, "filename is not valid Unicode (it holds a lone surrogate); give a plain name such as 'song.wav'") from None
    if len(encoded) > MAX_FILENAME_BYTES:
        raise ApiError(422, f"filename is {len(encoded)} bytes long; at most {MAX_FILENAME_BYTES}")
    return name


def decode_audio(audio: bytes, filename: str, max_seconds: float) -> tuple[np.ndarray, int]:
    """Mono float32 samples and the sample rate of an uploaded file, as dance.music reads a file
    (channels averaged); 422 when unreadable, at an odd sample rate or longer than ``max_seconds``,
    found from the header and enforced while decoding (a header can lie)."""
    try:
        with sf.SoundFile(io.BytesIO(audio)) as sound:
            rate, channels = int(sound.samplerate), int(sound.channels)
            if not MIN_SAMPLE_RATE <= rate <= MAX_SAMPLE_RATE:
                raise ApiError(422, f"the uploaded audio {filename!r} has a sample rate of {rate} Hz; {MIN_SAMPLE_RATE}-{MAX_SAMPLE_RATE} Hz are accepted")
            if not 1 <= channels <= MAX_CHANNELS:
                raise ApiError(422, f"the uploaded audio {filename!r} has {channels} channels; at most {MAX_CHANNELS}")
            limit = int(max_seconds * rate)
            declared = sound.frames
            if 0 < declared < 2**62 and declared > limit:
                raise ApiError(422, _too_long(filename, declared / rate, max_seconds))
            parts, total = [], 0
            while True:
                block = sound.read(BLOCK_FRAMES, dtype="float32", always_2d=True)
                if not len(block):
                    break
                total += len(block)
                if total > limit:
                    raise ApiError(422, _too_long(filename, None, max_seconds))
                parts.append(block.mean(axis=1))
    except (sf.LibsndfileError, RuntimeError, TypeError) as exc:
        return _decode_with_ffmpeg(audio, filename, max_seconds, exc)
    samples = np.concatenate(parts) if parts else np.zeros(0, np.float32)
    return samples.astype(np.float32, copy=False), rate


def _decode_with_ffmpeg(audio: bytes, filename: str, max_seconds: float, error: Exception) -> tuple[np.ndarray, int]:
    """What libsndfile cannot read (m4a/AAC...), through ffmpeg, which stops just past ``max_seconds``
    so a lying header costs no more than the limit. MP4 keeps its index at the end: a file, not a pipe."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / ("upload" + Path(filename).suffix[:16])
        path.write_bytes(audio)
        samples = ffmpeg_decode(path, max_seconds=max_seconds + 1.0)
    if samples is None or not len(samples):
        # libsndfile's own reason ("Format not recognised."), not its message, which names the
        # in-memory buffer it was handed (a Python repr with an address) rather than the upload.
        reason = getattr(error, "error_string", None) or str(error)
        raise ApiError(422, f"cannot read the uploaded audio {filename!r}: not a wav, flac, ogg, mp3 or m4a file it can decode ({reason})"[:400])
    if len(samples) > max_seconds * SR:
        raise ApiError(422, _too_long(filename, None, max_seconds))
    return samples, SR


def _too_long(filename: str, seconds: float | None, max_seconds: float) -> str:
    length = f"{seconds:.0f} s long" if seconds is not None else f"longer than {max_seconds:g} s"
    return f"the uploaded audio {filename!r} is {length}; this service takes tracks of at most {max_seconds:g} s (its max_track_seconds setting): cut it"
