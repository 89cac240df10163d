"""A real-music test set: mixed excerpts of recorded songs and their reference beats.

``python -m dance.data.real_music --songs DIR --out DIR`` takes a folder of songs in either form:

- a Frets on Fire song folder (``song.ogg`` with ``guitar.ogg`` / ``rhythm.ogg`` / ``drums.ogg``
  stems, ``notes.mid`` whose tempo events are the beat grid, ``song.ini`` whose ``delay`` in ms
  shifts it), as Debian's ``fretsonfire-songs-*`` packages install them (``make real-music``);
- any audio file (wav, flac, ogg, mp3) with a beats file of the same stem (``.beats`` or
  ``.txt``: one time in seconds per line, further columns ignored, as in common beat-tracking
  datasets).

It writes ``<slug>.wav`` (the stems mixed to mono, ``--seconds`` from ``--start``), ``<slug>.beats``
(the reference beats inside the excerpt, in seconds from its start) and ``manifest.json``.

A tempo map's phase is only as good as the chart author's ear (tens of ms off here), while the
F-measure's window is +-70 ms, so by default the grid of a tempo map is moved, by at most
``--max-shift-ms``, to where the mix's onsets are strongest, and the manifest records the shift;
beats files are checked the same way and only reported.
"""

from __future__ import annotations

import argparse
import configparser
import re
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import librosa
import numpy as np
import soundfile as sf

from dance.data.store import atomic_write, save_json
from dance.music import AUDIO_SUFFIXES, MusicError, read_audio

STEMS = ("song", "guitar", "rhythm", "drums")
BEATS_SUFFIXES = (".beats", ".txt")
ALIGN_SR = 22050
ALIGN_HOP = 64
"""~2.9 ms onset frames for the phase check."""
ALIGN_STEP_MS = 2.0
ALIGN_FFT = 512


class RealMusicError(ValueError):
    """A song folder or beats file that cannot be read; the message names it."""


@dataclass
class Reference:
    """One song's full-length mono audio at ``sr``, its beats ``(B,)`` in seconds and where they came from."""

    name: str
    audio: np.ndarray
    sr: int
    beats: np.ndarray
    kind: str
    source: str


@dataclass
class Excerpt:
    """What the manifest records of one written excerpt."""

    name: str
    audio: str
    beats: str
    source: str
    reference: str
    start: float
    seconds: float
    n_beats: int
    bpm: float
    phase_shift_ms: float
    phase_applied: bool


def tempo_map_beats(midi: str | Path, until: float) -> np.ndarray:
    """Quarter-note times ``(B,)`` in seconds from tick 0 of a MIDI file's tempo map, up to ``until``."""
    import mido

    try:
        song = mido.MidiFile(str(midi))
    except (OSError, EOFError, ValueError) as exc:
        raise RealMusicError(f"{midi}: not a readable MIDI file ({exc})") from exc
    changes, tick = [], 0
    # Tempo events may sit on any track; tick positions are per track.
    for track in song.tracks:
        tick = 0
        for message in track:
            tick += message.time
            if message.type == "set_tempo":
                changes.append((tick, message.tempo))
    changes = sorted(changes) or [(0, 500_000)]
    if changes[0][0] > 0:
        changes.insert(0, (0, 500_000))  # MIDI's default tempo, 120 BPM, until the first event
    ticks_per_beat = song.ticks_per_beat
    beats, time, beat_tick = [], 0.0, 0
    for i, (start, tempo) in enumerate(changes):
        end = changes[i + 1][0] if i + 1 < len(changes) else None
        seconds_per_tick = tempo / 1e6 / ticks_per_beat
        while (end is None or beat_tick < end) and time + (beat_tick - start) * seconds_per_tick <= until:
            beats.append(time + (beat_tick - start) * seconds_per_tick)
            beat_tick += ticks_per_beat
        if end is None:
            break
        time += (end - start) * seconds_per_tick
    return np.asarray(beats, dtype=np.float64)


def read_beats_file(path: str | Path) -> np.ndarray:
    """Beat times ``(B,)`` in seconds from a file of one time per line (first column), sorted."""
    times = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        fields = line.replace(",", " ").split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            times.append(float(fields[0]))
        except ValueError as exc:
            raise RealMusicError(f"{path}:{number}: expected a time in seconds, got {fields[0]!r}") from exc
    if not times:
        raise RealMusicError(f"{path}: no beat times")
    return np.sort(np.asarray(times, dtype=np.float64))


def _load_mono(path: Path) -> tuple[np.ndarray, int]:
    try:
        return read_audio(path)
    except MusicError as exc:
        raise RealMusicError(str(exc)) from exc


def beats_file_for(audio: str | Path) -> Path | None:
    """The beats file beside ``audio`` (same stem, `BEATS_SUFFIXES`), or None."""
    audio = Path(audio)
    return next((audio.with_suffix(s) for s in BEATS_SUFFIXES if audio.with_suffix(s).is_file()), None)


def song_ini(path: Path, default_name: str) -> tuple[float, str]:
    """``(delay in seconds, song name)`` from a Frets on Fire ``song.ini`` (0 and ``default_name``
    for what it does not say, or when there is none)."""
    if not path.is_file():
        return 0.0, default_name
    ini = configparser.ConfigParser(interpolation=None)
    try:
        # Song packs are written in many encodings; only the name could suffer from a wrong guess.
        ini.read_string(path.read_bytes().decode("utf-8", errors="replace"), source=str(path))
        delay_ms = ini.get("song", "delay", fallback="0").strip() or "0"
        return float(delay_ms) / 1000.0, ini.get("song", "name", fallback=default_name).strip() or default_name
    except configparser.Error as exc:
        raise RealMusicError(f"{path}: not a readable song.ini ({exc})") from exc
    except ValueError as exc:
        raise RealMusicError(f"{path}: delay must be a number of milliseconds, got {delay_ms!r}") from exc


def fof_reference(folder: Path) -> Reference:
    """A Frets on Fire song folder: its stems mixed, its tempo map shifted by ``song.ini``'s delay."""
    stems = [folder / f"{stem}.ogg" for stem in STEMS if (folder / f"{stem}.ogg").is_file()]
    if not stems or not (folder / "notes.mid").is_file():
        raise RealMusicError(f"{folder}: a Frets on Fire song needs song.ogg (or other stems) and notes.mid")
    parts = [_load_mono(stem) for stem in stems]
    rates = {sr for _, sr in parts}
    if len(rates) != 1:
        raise RealMusicError(f"{folder}: the stems have different sample rates {sorted(rates)}")
    length = max(len(y) for y, _ in parts)
    mix = np.zeros(length, np.float32)
    for y, _ in parts:
        mix[: len(y)] += y
    peak = float(np.abs(mix).max())
    if peak > 1.0:  # stems summed can clip; scale the mix, as the game's mixer would
        mix /= peak
    sr = rates.pop()
    delay, name = song_ini(folder / "song.ini", folder.name)
    beats = tempo_map_beats(folder / "notes.mid", until=length / sr) + delay
    return Reference(name, mix, sr, beats[beats >= 0], "tempo map", str(folder.name))


def file_reference(audio: Path, beats: Path) -> Reference:
    """An audio file and its beats file."""
    y, sr = _load_mono(audio)
    return Reference(audio.stem, y, sr, read_beats_file(beats), "beats file", audio.name)


def find_references(songs: Path) -> list[Reference]:
    """Every song under ``songs``: Frets on Fire folders (any depth) and audio files with a beats file."""
    if not songs.is_dir():
        raise RealMusicError(f"{songs}: no such folder")
    found = [fof_reference(midi.parent) for midi in sorted(songs.rglob("notes.mid"))]
    for audio in sorted(p for p in songs.rglob("*") if p.suffix.lower() in AUDIO_SUFFIXES):
        if (audio.parent / "notes.mid").is_file():
            continue
        beats = beats_file_for(audio)
        if beats is not None:
            found.append(file_reference(audio, beats))
    if not found:
        raise RealMusicError(f"{songs}: no Frets on Fire song folders and no audio files with a .beats/.txt file")
    return found


def phase_shift(y: np.ndarray, sr: int, beats: np.ndarray, max_shift_ms: float) -> float:
    """Seconds to add to ``beats`` so they sit where the onset envelope of ``y`` is strongest on
    average, searched in steps of 2 ms within +-``max_shift_ms``."""
    if sr != ALIGN_SR:
        y = librosa.resample(y, orig_sr=sr, target_sr=ALIGN_SR)
    envelope = librosa.onset.onset_strength(y=y, sr=ALIGN_SR, hop_length=ALIGN_HOP, n_fft=ALIGN_FFT)
    times = librosa.frames_to_time(np.arange(len(envelope)), sr=ALIGN_SR, hop_length=ALIGN_HOP)
    shifts = np.arange(-max_shift_ms, max_shift_ms + 1e-9, ALIGN_STEP_MS) / 1000.0
    inside = beats[(beats + shifts.min() >= times[0]) & (beats + shifts.max() <= times[-1])]
    if len(inside) < 4:
        return 0.0
    strength = [np.interp(inside + shift, times, envelope).mean() for shift in shifts]
    return float(shifts[int(np.argmax(strength))])


def slug(name: str) -> str:
    """A file name for a song title: lower case, words joined by ``_``."""
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "song"


def write_excerpt(reference: Reference, out: Path, start: float, seconds: float, align: bool, max_shift_ms: float) -> Excerpt:
    """Cut ``seconds`` of ``reference`` from ``start`` (earlier for a shorter song) into ``out``."""
    total = len(reference.audio) / reference.sr
    start = max(0.0, min(start, total - seconds))
    stop = min(total, start + seconds)
    clip = reference.audio[int(round(start * reference.sr)) : int(round(stop * reference.sr))]
    shift = phase_shift(clip, reference.sr, reference.beats - start, max_shift_ms)
    beats = reference.beats - start + (shift if align else 0.0)
    beats = beats[(beats >= 0) & (beats < stop - start)]
    name = slug(reference.name)
    atomic_write(out / f"{name}.wav", lambda tmp: sf.write(tmp, clip, reference.sr, format="WAV", subtype="PCM_16"))
    atomic_write(out / f"{name}.beats", lambda tmp: tmp.write_text("".join(f"{t:.4f}\n" for t in beats)))
    bpm = 60.0 / float(np.median(np.diff(beats))) if len(beats) > 1 else 0.0
    return Excerpt(name, f"{name}.wav", f"{name}.beats", reference.source, reference.kind, round(start, 3), round(stop - start, 3),
                   len(beats), round(bpm, 2), round(shift * 1000, 1), align)


def build(songs: Path, out: Path, start: float, seconds: float, align: str, max_shift_ms: float) -> list[Excerpt]:
    """Write every song's excerpt and beats into ``out`` and a ``manifest.json`` listing them."""
    references = find_references(songs)
    # Checked before anything is written: the second song would overwrite the first one's files.
    names = [slug(r.name) for r in references]
    if len(set(names)) != len(names):
        shared = sorted({n for n in names if names.count(n) > 1})
        sources = [r.source for r, name in zip(references, names) if name in shared]
        raise RealMusicError(f"songs {sources} would all be written as {shared}: rename one (its song.ini name or its file)")
    out.mkdir(parents=True, exist_ok=True)
    excerpts = []
    for reference in references:
        apply = align == "all" or (align == "tempo-maps" and reference.kind == "tempo map")
        excerpts.append(write_excerpt(reference, out, start, seconds, apply, max_shift_ms))
    save_json(out / "manifest.json", {"songs": [asdict(e) for e in excerpts], "start": start, "seconds": seconds,
                                      "align": align, "max_shift_ms": max_shift_ms})
    return excerpts


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m dance.data.real_music", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="Songs, in either form:\n" + __doc__.split("\n\n")[2])
    parser.add_argument("--songs", type=Path, required=True, help="folder of Frets on Fire song folders and/or audio files with beats files")
    parser.add_argument("--out", type=Path, required=True, help="folder for the excerpts, beats files and manifest.json")
    parser.add_argument("--start", type=float, default=30.0, help="second of each song the excerpt starts at, past most intros (default: 30; earlier for a short song)")
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each excerpt (default: 60)")
    parser.add_argument("--align", choices=("tempo-maps", "all", "none"), default="tempo-maps",
                        help="which references to move to the phase where the mix's onsets peak (default: tempo-maps; the shift is always reported)")
    parser.add_argument("--max-shift-ms", type=float, default=80.0, help="largest phase shift searched (default: 80)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not (args.seconds > 0 and args.start >= 0 and args.max_shift_ms >= 0):
        print("error: --seconds must be > 0, --start and --max-shift-ms >= 0", file=sys.stderr)
        return 2
    try:
        excerpts = build(args.songs, args.out, args.start, args.seconds, args.align, args.max_shift_ms)
    except RealMusicError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for e in excerpts:
        print(f"{e.name}: {e.seconds:.0f} s from {e.start:.0f} s, {e.n_beats} beats at {e.bpm:.1f} BPM ({e.reference}), "
              f"phase {e.phase_shift_ms:+.0f} ms{' applied' if e.phase_applied else ''}")
    print(f"wrote {len(excerpts)} songs to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
