"""Beat tracking on songs with reference beats: the tracker of ``dance.beats`` against the AIST++
recipe that ``dance.music`` ran on every song before it, and the speed of ``music_features``.

    python -m bench.beat_tracking --songs DIR [--songs DIR2] [--synthetic N] [--out FILE.md]

``--songs`` takes a folder of audio files with a beats file each (``<stem>.beats`` or
``<stem>.txt``, one time in seconds per line), as ``python -m dance.data.real_music`` writes
them (``make real-music``: ``--songs demo-out/real-music/sectoid``). ``--synthetic N`` adds N songs of
``dance.data.synth_music`` at random tempos (60-200 BPM), genres and seeds, named without AIST
ids, with their exact beats. Scores are mir_eval's: F-measure (+-70 ms), CMLt and AMLt, on beats
after the first 5 s. A tempo counts when it is within 4 % of the reference's (median inter-beat
interval), or of half of it for references above 160 BPM ("half").
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import librosa
import mir_eval
import numpy as np
import soundfile as sf

from bench.common import BenchError, BenchUsageError, bench_main, fmt, machine_info, markdown_table, report_header, write_report
from dance import beats as beat_tracking
from dance.data.real_music import BEATS_SUFFIXES, read_beats_file
from dance.data.synth_music import GENRES, synth_track
from dance.music import AUDIO_SUFFIXES, FPS, HOP, SR, music_features, read_audio

PROG = "python -m bench.beat_tracking"
TEMPO_TOLERANCE = 0.04
HALF_TIME_ABOVE_BPM = 160.0
SYNTH_BPM = (60.0, 200.0)
# Seeds of the held-out synthetic songs start here: far from the small seeds the tests and the
# synthetic corpus use.
SYNTH_SEED_BASE = 900_000


@dataclass(frozen=True)
class BeatBenchConfig:
    """Everything that shapes a run; saved as <out>.json next to the report."""

    songs: tuple[str, ...] = ()
    synthetic: int = 0
    synthetic_seconds: float = 30.0
    seed: int = 0
    speed_seconds: float = 180.0
    tracker_version: str = beat_tracking.TRACKER_VERSION
    tracker: dict = field(default_factory=lambda: {
        "prior_bpm": beat_tracking.PRIOR_BPM, "prior_octaves": beat_tracking.PRIOR_OCTAVES,
        "tightness": beat_tracking.TIGHTNESS, "kick_hz": beat_tracking.KICK_HZ,
        "local_range": beat_tracking.LOCAL_RANGE, "tempo_change": beat_tracking.TEMPO_CHANGE,
        "snare_hz": beat_tracking.SNARE_HZ, "phase_veto": beat_tracking.PHASE_VETO})


@dataclass
class Song:
    name: str
    audio: np.ndarray
    reference: np.ndarray
    group: str


@dataclass
class Scored:
    f: float
    cmlt: float
    amlt: float
    bpm: float
    seconds: float


def aist_recipe_beats(y: np.ndarray) -> tuple[np.ndarray, float]:
    """Beat times (B,) and tempo of the AIST++ recipe without a prior: what ``music_features``
    gave every non-AIST song before ``dance.beats``."""
    envelope = librosa.onset.onset_strength(y=y, sr=SR, hop_length=HOP)
    tempo, frames = librosa.beat.beat_track(onset_envelope=envelope, sr=SR, hop_length=HOP,
                                            start_bpm=120.0, tightness=100)
    return frames / FPS, float(np.atleast_1d(tempo)[0])


def score(reference: np.ndarray, estimate: np.ndarray) -> tuple[float, float, float]:
    """F-measure, CMLt, AMLt of beat times (s) after mir_eval's 5 s trim."""
    ref, est = mir_eval.beat.trim_beats(reference), mir_eval.beat.trim_beats(np.asarray(estimate, float))
    if ref.size < 2 or est.size < 2:
        return 0.0, 0.0, 0.0
    _, cmlt, _, amlt = mir_eval.beat.continuity(ref, est)
    return float(mir_eval.beat.f_measure(ref, est)), float(cmlt), float(amlt)


def reference_bpm(reference: np.ndarray) -> float:
    return 60.0 / float(np.median(np.diff(reference)))


def tempo_level(bpm: float, reference: float) -> str:
    """"ok", "half" (a reference above 160 BPM at half time, which counts) or the ratio."""
    if abs(bpm / reference - 1.0) <= TEMPO_TOLERANCE:
        return "ok"
    if reference > HALF_TIME_ABOVE_BPM and abs(2.0 * bpm / reference - 1.0) <= TEMPO_TOLERANCE:
        return "half"
    return f"x{bpm / reference:.2f}"


def folder_songs(folder: Path) -> list[Song]:
    """The audio files of ``folder`` with a beats file of the same stem."""
    if not folder.is_dir():
        raise BenchError(f"--songs {folder}: not a folder")
    songs = []
    for audio in sorted(p for p in folder.iterdir() if p.suffix.lower() in AUDIO_SUFFIXES):
        beats = next((audio.with_suffix(s) for s in BEATS_SUFFIXES if audio.with_suffix(s).is_file()), None)
        if beats is None:
            continue
        # Decoded and resampled as music_features does, so both trackers hear its samples.
        y, rate = read_audio(audio)
        if rate != SR:
            y = librosa.resample(y, orig_sr=rate, target_sr=SR)
        songs.append(Song(audio.stem, y, read_beats_file(beats), folder.name))
    if not songs:
        raise BenchError(f"--songs {folder}: no audio file with a .beats or .txt file beside it")
    return songs


def synthetic_songs(n: int, seconds: float, seed: int, folder: Path) -> list[Song]:
    """``n`` synthetic songs named ``song_XX.wav`` at random tempos, genres and seeds."""
    rng = np.random.default_rng(seed)
    songs = []
    for i in range(n):
        bpm = float(np.round(rng.uniform(*SYNTH_BPM), 1))
        genre = GENRES[int(rng.integers(len(GENRES)))]
        track = synth_track(folder / f"song_{i:02d}.wav", bpm=bpm, genre=genre, seconds=seconds,
                            seed=SYNTH_SEED_BASE + 1000 * seed + i)
        y, _ = sf.read(track.path, dtype="float32")
        songs.append(Song(f"song_{i:02d} ({genre} {bpm:g})", y, track.beat_times, "synthetic"))
    return songs


def evaluate(song: Song, cache: Path) -> tuple[Scored, Scored, bool]:
    """The old recipe and the new column 34 of ``music_features`` (beats at 60 FPS frames) on one
    song, and whether the new tracker reported a tempo change."""
    start = time.perf_counter()
    old_beats, old_bpm = aist_recipe_beats(song.audio)
    old_s = time.perf_counter() - start
    start = time.perf_counter()
    tracked = beat_tracking.track_beats(song.audio, SR, HOP)
    new_s = time.perf_counter() - start
    features = music_features(song.audio, sr=SR, cache_dir=cache)
    new_beats = features.beats / FPS
    old = Scored(*score(song.reference, old_beats), old_bpm, old_s)
    new = Scored(*score(song.reference, new_beats), features.bpm, new_s)
    if features.bpm != tracked.tempo:
        raise BenchError(f"{song.name}: music_features' bpm {features.bpm} is not the tracker's {tracked.tempo}")
    return old, new, features.tempo_varies


HEADERS = ["group", "song", "ref BPM", "old BPM", "new BPM", "old tempo", "new tempo", "old F", "new F",
           "old CMLt", "new CMLt", "old AMLt", "new AMLt", "old s", "new s", "tempo change"]


def speed(seconds: float, cache: Path) -> list[list[str]]:
    """``music_features`` on one synthetic song of ``seconds``: the old recipe (what it computed
    before this tracker), with the AIST prior, and without one (the tracker)."""
    with tempfile.TemporaryDirectory() as tmp:
        track = synth_track(Path(tmp) / "mPO4.wav", bpm=120.0, genre="PO", seconds=seconds, seed=1)
        y, _ = sf.read(track.path, dtype="float32")
    rows = []

    def old_features() -> None:
        envelope = librosa.onset.onset_strength(y=y, sr=SR, hop_length=HOP)
        librosa.feature.mfcc(y=y, sr=SR, n_mfcc=20, hop_length=HOP)
        librosa.feature.chroma_cens(y=y, sr=SR, hop_length=HOP, n_chroma=12)
        librosa.onset.onset_detect(onset_envelope=envelope, sr=SR, hop_length=HOP)
        librosa.beat.beat_track(onset_envelope=envelope, sr=SR, hop_length=HOP, start_bpm=120.0, tightness=100)

    runs = [("before (AIST recipe, estimated tempo)", old_features),
            ("now, AIST prior (bpm=120)", lambda: music_features(y, sr=SR, bpm=120.0, cache_dir=cache / "a")),
            ("now, no prior (dance.beats)", lambda: music_features(y, sr=SR, cache_dir=cache / "b"))]
    times = {}
    for label, run in runs:
        start = time.perf_counter()
        run()
        times[label] = time.perf_counter() - start
    base = times[runs[0][0]]
    for label, _ in runs:
        rows.append([label, fmt(seconds, 0), fmt(times[label], 2), fmt(times[label] / base, 2)])
    return rows


def run(config: BeatBenchConfig, out: Path | None, command: str) -> None:
    machine = machine_info()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        songs = [song for folder in config.songs for song in folder_songs(Path(folder))]
        if config.synthetic:
            songs += synthetic_songs(config.synthetic, config.synthetic_seconds, config.seed, tmp)
        if not songs:
            raise BenchUsageError("nothing to measure: give --songs DIR and/or --synthetic N")
        # numba compiles librosa's beat tracker on its first call: not a cost of any one song.
        warm_up = songs[0].audio[: 5 * SR]
        aist_recipe_beats(warm_up)
        beat_tracking.track_beats(warm_up, SR, HOP)
        rows, by_group = [], {}
        for song in songs:
            print(f"{song.group}/{song.name} ...", file=sys.stderr, flush=True)
            old, new, varies = evaluate(song, tmp / "cache")
            ref = reference_bpm(song.reference)
            rows.append([song.group, song.name, fmt(ref), fmt(old.bpm), fmt(new.bpm), tempo_level(old.bpm, ref),
                         tempo_level(new.bpm, ref), fmt(old.f, 3), fmt(new.f, 3), fmt(old.cmlt, 3), fmt(new.cmlt, 3),
                         fmt(old.amlt, 3), fmt(new.amlt, 3), fmt(old.seconds, 2), fmt(new.seconds, 2),
                         "yes" if varies else "no"])
            by_group.setdefault(song.group, []).append((old, new, tempo_level(old.bpm, ref), tempo_level(new.bpm, ref)))
        means = []
        for group, results in by_group.items():
            def mean(pick):
                return fmt(float(np.mean([pick(r) for r in results])), 3)
            means.append([group, len(results),
                          mean(lambda r: r[0].f), mean(lambda r: r[1].f), mean(lambda r: r[0].cmlt), mean(lambda r: r[1].cmlt),
                          mean(lambda r: r[0].amlt), mean(lambda r: r[1].amlt),
                          sum(r[2] in ("ok", "half") for r in results), sum(r[3] in ("ok", "half") for r in results),
                          mean(lambda r: r[0].seconds), mean(lambda r: r[1].seconds)])
        speed_rows = speed(config.speed_seconds, tmp / "speed") if config.speed_seconds > 0 else []
    parts = [
        report_header("Beat tracking: dance.beats against the AIST++ recipe", command, config, machine),
        "Old: `librosa.beat.beat_track` on the onset envelope from 120 BPM, tightness 100 (the recipe for "
        "songs without an AIST prior before `dance.beats`). New: column 34 and `bpm` of "
        "`dance.music.music_features` (beats at 60 FPS frames). `tempo`: `ok` within 4 % of the reference, "
        "`half` half of a reference above 160 BPM (counts), else the ratio. `s`: seconds of tracking "
        "(old: onset envelope + beat_track; new: `dance.beats.track_beats` with its mel spectrogram).\n",
        markdown_table(HEADERS, rows),
        "Means per group (`tempo ok`: songs at the reference tempo or, above 160 BPM, half of it):\n",
        markdown_table(["group", "songs", "old F", "new F", "old CMLt", "new CMLt", "old AMLt", "new AMLt",
                        "old tempo ok", "new tempo ok", "old s", "new s"], means),
    ]
    if speed_rows:
        parts += [f"`music_features` on one {config.speed_seconds:g}-s synthetic song, no cache:\n",
                  markdown_table(["features", "song s", "wall s", "x before"], speed_rows)]
    write_report("\n".join(parts), out, config, machine, command)


def parse_args(argv: Sequence[str] | None) -> tuple[BeatBenchConfig, Path | None]:
    defaults = BeatBenchConfig()
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("--songs", action="append", type=Path, default=[],
                        help="folder of audio files with <stem>.beats or <stem>.txt reference beats (repeatable)")
    parser.add_argument("--synthetic", type=int, default=defaults.synthetic,
                        help="also N held-out synthetic songs at random tempos 60-200 BPM (default %(default)s)")
    parser.add_argument("--synthetic-seconds", type=float, default=defaults.synthetic_seconds,
                        help="length of each synthetic song, s (default %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the synthetic songs' tempos, genres and audio (default %(default)s)")
    parser.add_argument("--speed-seconds", type=float, default=defaults.speed_seconds,
                        help="length of the song music_features is timed on, s; 0 skips the timing (default %(default)s)")
    parser.add_argument("--out", type=Path, help="also write the markdown report here (and the config as <out>.json)")
    args = parser.parse_args(argv)
    if args.synthetic < 0 or args.synthetic_seconds < 5 or args.speed_seconds < 0:
        parser.error("--synthetic must be >= 0, --synthetic-seconds >= 5 (mir_eval skips the first 5 s), --speed-seconds >= 0")
    config = BeatBenchConfig(songs=tuple(str(p) for p in args.songs), synthetic=args.synthetic,
                             synthetic_seconds=args.synthetic_seconds, seed=args.seed, speed_seconds=args.speed_seconds)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
