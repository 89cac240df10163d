"""Synthetic music with known beats: drums, bass and a melody in the style of an AIST genre.

The synthetic corpus needs music whose true beats we know exactly, so that dancers can be
rendered on them and the music features can be checked against them. Each track is a small
song: a drum kit (kick, snare or clap, hats), a bass line and a melody over a four-chord loop,
with genre-dependent patterns, swing, timbres and density, and accents that vary per beat, per
bar and per phrase so that the onset envelope and the loudness have structure to follow.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy.signal import lfilter

from dance.data.store import atomic_write, save_json

SR = 30720
GENRES = ("BR", "PO", "LO", "MH", "LH", "HO", "WA", "KR", "JS", "JB")
STEPS_PER_BAR = 16  # the drum grid is in 16th notes
BEATS_PER_BAR = 4
PHRASE_BARS = 8
# The loudness envelope is sampled like the music features (hop 512 at 30720 Hz = 60 per second).
ENVELOPE_HOP = 512
MIN_BPM, MAX_BPM = 40.0, 240.0


@dataclass(frozen=True)
class GenreStyle:
    """How one genre sounds. Patterns are 16 steps per bar, 1 where the instrument hits."""

    kick: str
    snare: str
    hats: str
    open_hat: str
    swing: float  # delay of the off-beat 16ths/8ths, as a fraction of a 16th note
    kick_hz: float  # where the kick's pitch sweep ends
    kick_decay: float  # seconds
    clap: bool  # clap instead of a snare
    bass_wave: str  # "sine" | "saw" | "square"
    bass_steps: str  # 16-step pattern of bass notes
    lead_wave: str  # "sine" | "triangle" | "square" | "saw"
    lead_density: float  # probability of a melody note on each 8th
    minor: bool


def _pattern(steps: str) -> np.ndarray:
    bits = np.array([c == "x" for c in steps], dtype=bool)
    assert bits.size == STEPS_PER_BAR, steps
    return bits


# Every quarter-note beat carries a kick or a snare in every genre, so the beat is always audible;
# the genres differ in what happens between the beats.
STYLES: dict[str, GenreStyle] = {
    # break: syncopated breakbeat kicks, busy 16th hats, heavy swing
    "BR": GenreStyle("x.....x...x.....", "....x.......x...", "xxxxxxxxxxxxxxxx", "..............x.",
                     0.22, 50.0, 0.30, False, "square", "x.....x...x.....", "square", 0.45, True),
    # pop: four on the floor, straight 8th hats, bright major melody
    "PO": GenreStyle("x...x...x...x...", "....x.......x...", "x.x.x.x.x.x.x.x.", "................",
                     0.0, 55.0, 0.25, False, "saw", "x.x.x.x.x.x.x.x.", "triangle", 0.6, False),
    # locking: funk, swung 16ths, kick on 1 and 3 with pickups
    "LO": GenreStyle("x.......x.x.....", "....x.......x...", "x.xxx.xxx.xxx.xx", "......x.......x.",
                     0.30, 60.0, 0.22, False, "square", "x..x..x.x..x..x.", "square", 0.5, False),
    # middle hip-hop: boom-bap, lazy swing, sparse dark melody
    "MH": GenreStyle("x.........x.....", "....x.......x...", "x.x.x.x.x.x.x.x.", "................",
                     0.33, 45.0, 0.40, False, "sine", "x.........x.....", "sine", 0.3, True),
    # LA hip-hop: 808-style long kicks, 16th hats, clap
    "LH": GenreStyle("x.....x.x.......", "....x.......x...", "xxxxxxxxxxxxxxxx", "................",
                     0.12, 42.0, 0.55, True, "sine", "x.....x.x.......", "saw", 0.35, True),
    # house: four on the floor, off-beat open hats, clap on 2 and 4
    "HO": GenreStyle("x...x...x...x...", "....x.......x...", "x.x.x.x.x.x.x.x.", "..x...x...x...x.",
                     0.0, 52.0, 0.28, True, "saw", "..x...x...x...x.", "square", 0.5, False),
    # waacking: disco, four on the floor, busy hats, major
    "WA": GenreStyle("x...x...x...x...", "....x.......x...", "xxxxxxxxxxxxxxxx", "..x...x...x...x.",
                     0.05, 58.0, 0.20, True, "square", "x.xxx.xxx.xxx.xx", "saw", 0.65, False),
    # krump: heavy, sparse, hard kicks and loud snares
    "KR": GenreStyle("x.x.......x.....", "....x.......x...", "x...x...x...x...", "................",
                     0.15, 40.0, 0.45, False, "saw", "x.x.......x.....", "square", 0.25, True),
    # street jazz: pop-jazz groove, light swing
    "JS": GenreStyle("x.......x.....x.", "....x.......x...", "x.x.x.x.x.x.x.x.", "......x.........",
                     0.18, 58.0, 0.22, False, "sine", "x..x....x..x....", "triangle", 0.55, False),
    # ballet jazz: soft kick on every beat, gentle hats, flowing melody
    "JB": GenreStyle("x...x...x...x...", "....x.......x...", "x.x.x.x.x.x.x.x.", "................",
                     0.10, 65.0, 0.18, False, "sine", "x...x...x...x...", "sine", 0.8, False),
}

# Chord loops as scale degrees (0-based), one chord per bar.
_MAJOR = np.array([0, 2, 4, 5, 7, 9, 11])
_MINOR = np.array([0, 2, 3, 5, 7, 8, 10])
_LOOPS = ((0, 4, 5, 3), (0, 5, 3, 4), (0, 3, 4, 4), (5, 3, 0, 4), (0, 0, 3, 4))


@dataclass(frozen=True)
class SynthMusicConfig:
    """The parameters of one track; saved as JSON next to its wav."""

    bpm: float
    genre: str
    seconds: float
    seed: int
    sr: int = SR


@dataclass
class SynthTrack:
    """A generated track and its ground truth.

    beat_times: (B,) float64 seconds of the true quarter-note beats (beat 0 after a lead-in of
        less than one beat that depends on the seed).
    accents: (B,) float64 in 0..1, how strongly each beat is played.
    envelope: (F,) float64 in 0..1, the mix's loudness at ENVELOPE_HOP / sr steps (60 per second).
    """

    path: Path
    bpm: float
    genre: str
    seconds: float
    seed: int
    sr: int
    beat_times: np.ndarray
    accents: np.ndarray
    envelope: np.ndarray = field(repr=False)

    def energy(self, t: np.ndarray | float) -> np.ndarray:
        """Loudness envelope in 0..1 at times ``t`` (s, any shape); 0 outside the track."""
        times = np.arange(self.envelope.size) * (ENVELOPE_HOP / self.sr)
        return np.interp(np.asarray(t, dtype=np.float64), times, self.envelope, left=0.0, right=0.0)


def synth_track(path: str | os.PathLike, bpm: float, genre: str, seconds: float, seed: int,
                sr: int = SR) -> SynthTrack:
    """Synthesise a track, write it to ``path`` (mono 16-bit wav at ``sr``) and return its truth.

    Also writes ``path`` with suffix ``.json``: the SynthMusicConfig, beat times and accents.
    Deterministic for given arguments. Raises ValueError for an unknown genre, a BPM outside
    40..240, a non-positive length or sample rate, a negative seed.
    """
    config = _checked_config(bpm, genre, seconds, seed, sr)
    rng = np.random.default_rng([config.seed, int(round(config.bpm * 1000)), GENRES.index(genre)])
    style = STYLES[genre]
    n = int(round(config.seconds * sr))
    beat_s = 60.0 / config.bpm
    n_beats = int(np.ceil(config.seconds / beat_s - 1e-9))
    n_bars = int(np.ceil(n_beats / BEATS_PER_BAR))
    accents = _beat_accents(n_bars, rng)[:n_beats]
    beat_times = np.arange(n_beats) * beat_s

    mix = np.zeros(n, dtype=np.float64)
    _add_drums(mix, style, config, accents, rng)
    root_midi = int(rng.integers(40, 48))
    chords = np.array(_LOOPS[int(rng.integers(len(_LOOPS)))])
    _add_bass(mix, style, config, chords, root_midi, accents)
    _add_melody(mix, style, config, chords, root_midi, accents, rng)

    # A lead-in of a random fraction of a beat: songs of one tempo must not share a beat grid, or
    # neither the reward model nor the other-song controls could tell them apart by timing.
    lead_in = int(round(np.random.default_rng([config.seed, 7919]).uniform(0.0, beat_s) * sr))
    mix = np.concatenate([np.zeros(lead_in), mix])[:n]
    beat_times = beat_times + lead_in / sr
    on_track = beat_times < config.seconds
    beat_times, accents = beat_times[on_track], accents[on_track]

    mix *= 0.89 / max(np.abs(mix).max(), 1e-9)  # -1 dBFS peak
    out = Path(path)
    atomic_write(out, lambda tmp: sf.write(tmp, mix.astype(np.float32), sr, subtype="PCM_16",
                                           format="WAV"))
    save_json(out.with_suffix(".json"), {
        "config": asdict(config),
        "beat_times": beat_times.tolist(),
        "accents": accents.tolist(),
    })
    return SynthTrack(path=out, bpm=config.bpm, genre=genre, seconds=config.seconds,
                      seed=config.seed, sr=sr, beat_times=beat_times,
                      accents=accents, envelope=_loudness_envelope(mix))


def _checked_config(bpm: float, genre: str, seconds: float, seed: int, sr: int) -> SynthMusicConfig:
    if genre not in STYLES:
        raise ValueError(f"unknown genre {genre!r}; expected one of {', '.join(GENRES)}")
    if not (MIN_BPM <= float(bpm) <= MAX_BPM):
        raise ValueError(f"bpm must be within {MIN_BPM:g}..{MAX_BPM:g}, got {bpm}")
    if not float(seconds) > 0:
        raise ValueError(f"seconds must be positive, got {seconds}")
    if int(sr) <= 0:
        raise ValueError(f"sr must be positive, got {sr}")
    if int(seed) < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    return SynthMusicConfig(float(bpm), genre, float(seconds), int(seed), int(sr))


def _beat_accents(n_bars: int, rng: np.random.Generator) -> np.ndarray:
    """(n_bars * 4,) in 0..1: a downbeat-strong bar shape x a per-bar level x 8-bar phrases."""
    in_bar = np.array([1.0, 0.7, 0.85, 0.7])
    bar_level = rng.uniform(0.75, 1.0, size=n_bars)
    # Phrases of 8 bars swell from a quieter start; every other phrase is a calmer section.
    bar = np.arange(n_bars)
    phrase_shape = 0.75 + 0.25 * (bar % PHRASE_BARS) / (PHRASE_BARS - 1)
    section = np.where(_calm_bar(bar), 0.8, 1.0)
    per_bar = bar_level * phrase_shape * section
    return np.clip(np.repeat(per_bar, BEATS_PER_BAR) * np.tile(in_bar, n_bars), 0.0, 1.0)


def _calm_bar(bar: int) -> bool:
    """Every other 8-bar phrase is a calmer section (the same one _beat_accents softens)."""
    return (bar // PHRASE_BARS) % 2 == 1


def _fill_step(step: int) -> bool:
    """A snare roll in 16ths over the last beat of each 8-bar phrase leads into the next one."""
    return step % (PHRASE_BARS * STEPS_PER_BAR) >= PHRASE_BARS * STEPS_PER_BAR - 4


def _step_time(step: int, beat_s: float, swing: float) -> float:
    """Onset time (s) of 16th step ``step``; odd steps are pushed late by the swing."""
    sixteenth = beat_s / 4
    return step * sixteenth + (swing * sixteenth if step % 2 == 1 else 0.0)


def _place(mix: np.ndarray, sound: np.ndarray, t: float, gain: float, sr: int) -> None:
    start = int(round(t * sr))
    if start >= mix.size:
        return
    stop = min(mix.size, start + sound.size)
    mix[start:stop] += gain * sound[: stop - start]


def _add_drums(mix: np.ndarray, style: GenreStyle, cfg: SynthMusicConfig, accents: np.ndarray,
               rng: np.random.Generator) -> None:
    sr, beat_s = cfg.sr, 60.0 / cfg.bpm
    kick = _kick(sr, style.kick_hz, style.kick_decay)
    snare = _clap(sr, rng) if style.clap else _snare(sr, rng)
    hat = _hat(sr, 0.035, rng)
    open_hat = _hat(sr, 0.18, rng)
    patterns = [(kick, _pattern(style.kick), 1.0), (snare, _pattern(style.snare), 0.75),
                (hat, _pattern(style.hats), 0.22), (open_hat, _pattern(style.open_hat), 0.25)]
    n_steps = accents.size * 4
    for step in range(n_steps):
        t = _step_time(step, beat_s, style.swing)
        bar = step // STEPS_PER_BAR
        on_beat = step % 4 == 0
        # Hits between the beats follow the level of the beat they belong to, but softer.
        level = accents[step // 4] * (1.0 if on_beat else 0.6)
        for i, (sound, pattern, gain) in enumerate(patterns):
            hit = pattern[step % STEPS_PER_BAR]
            if i >= 2 and _calm_bar(bar):
                hit = hit and step % 4 == 0  # calm sections: hats on the beat only
            if hit:
                # Small random velocity changes keep repeated hits from sounding mechanical.
                _place(mix, sound, t, gain * level * rng.uniform(0.9, 1.0), sr)
        if _fill_step(step):
            _place(mix, snare, t, 0.5 * level * (0.6 + 0.1 * (step % 4)), sr)


def _add_bass(mix: np.ndarray, style: GenreStyle, cfg: SynthMusicConfig, chords: np.ndarray,
              root_midi: int, accents: np.ndarray) -> None:
    sr, beat_s = cfg.sr, 60.0 / cfg.bpm
    pattern = _pattern(style.bass_steps)
    scale = _MINOR if style.minor else _MAJOR
    hits = np.flatnonzero(pattern)
    for step in range(accents.size * 4):
        if not pattern[step % STEPS_PER_BAR]:
            continue
        bar = step // STEPS_PER_BAR
        degree = chords[bar % chords.size]
        midi = root_midi + scale[degree % 7] + 12 * (degree // 7)
        # A note lasts until the next bass hit in the pattern (legato), at most a beat.
        pos = step % STEPS_PER_BAR
        later = hits[hits > pos]
        gap = (later[0] if later.size else STEPS_PER_BAR + hits[0]) - pos
        length = min(gap, 4) * beat_s / 4
        note = _tone(sr, _hz(midi), length, style.bass_wave, attack=0.005, release=0.03)
        note = _lowpass(note, 600.0, sr)
        _place(mix, note, _step_time(step, beat_s, style.swing), 0.35 * accents[step // 4], sr)


def _add_melody(mix: np.ndarray, style: GenreStyle, cfg: SynthMusicConfig, chords: np.ndarray,
                root_midi: int, accents: np.ndarray, rng: np.random.Generator) -> None:
    sr, beat_s = cfg.sr, 60.0 / cfg.bpm
    scale = _MINOR if style.minor else _MAJOR
    degree_now = 0
    for eighth in range(accents.size * 2):
        bar = eighth // 8
        density = style.lead_density * (0.5 if _calm_bar(bar) else 1.0)
        if rng.random() > density:
            continue
        chord = chords[bar % chords.size]
        # A random walk over the scale that leans towards the chord tones on the beat.
        if eighth % 2 == 0:
            degree_now = chord + int(rng.choice([0, 2, 4]))
        else:
            degree_now += int(rng.choice([-2, -1, 1, 2]))
        degree_now = int(np.clip(degree_now, -3, 12))
        midi = root_midi + 24 + scale[degree_now % 7] + 12 * (degree_now // 7)
        length = beat_s / 2 * (2 if rng.random() < 0.3 else 1)
        note = _tone(sr, _hz(midi), length, style.lead_wave, attack=0.01, release=0.06,
                     vibrato_hz=5.0)
        _place(mix, note, _step_time(eighth * 2, beat_s, style.swing),
               0.12 * accents[eighth // 2], sr)


def _hz(midi: float) -> float:
    return 440.0 * 2.0 ** ((midi - 69) / 12)


def _kick(sr: int, end_hz: float, decay: float) -> np.ndarray:
    t = np.arange(int(sr * (decay * 3 + 0.02))) / sr
    freq = end_hz + (end_hz * 3.5) * np.exp(-t / 0.03)  # the pitch drop makes the "thump"
    phase = 2 * np.pi * np.cumsum(freq) / sr
    click = np.exp(-t / 0.002) * 0.3
    return (np.sin(phase) + click) * np.exp(-t / decay)


def _snare(sr: int, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(int(sr * 0.25)) / sr
    noise = np.diff(rng.standard_normal(t.size + 1)) * 0.5  # first difference: a brighter noise
    body = np.sin(2 * np.pi * 185.0 * t) * np.exp(-t / 0.04)
    return 0.6 * noise * np.exp(-t / 0.07) + 0.5 * body


def _clap(sr: int, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(int(sr * 0.25)) / sr
    noise = np.diff(rng.standard_normal(t.size + 1)) * 0.5
    # Three quick bursts then a tail, like several hands not quite together.
    env = sum(np.where(t >= d, np.exp(-(t - d) / 0.006), 0.0) for d in (0.0, 0.010, 0.020))
    env = env + 0.6 * np.where(t >= 0.02, np.exp(-(t - 0.02) / 0.08), 0.0)
    return 0.7 * noise * env


def _hat(sr: int, decay: float, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(int(sr * decay * 5)) / sr
    noise = np.diff(rng.standard_normal(t.size + 2), n=2) * 0.3  # second difference: hiss only
    return noise * np.exp(-t / decay)


def _tone(sr: int, hz: float, seconds: float, wave: str, attack: float, release: float,
          vibrato_hz: float = 0.0) -> np.ndarray:
    t = np.arange(max(1, int(sr * seconds))) / sr
    phase = hz * t
    if vibrato_hz > 0:
        # +-0.3 % pitch wobble: the phase offset whose derivative is 0.003 * hz * cos(...)
        phase = phase + 0.003 * hz / (2 * np.pi * vibrato_hz) * np.sin(2 * np.pi * vibrato_hz * t)
    cycle = phase % 1.0
    if wave == "sine":
        y = np.sin(2 * np.pi * phase)
    elif wave == "triangle":
        y = 4 * np.abs(cycle - 0.5) - 1
    elif wave == "square":
        y = np.where(cycle < 0.5, 0.7, -0.7)
    elif wave == "saw":
        y = 2 * cycle - 1
    else:
        raise ValueError(f"unknown wave {wave!r}")
    env = np.minimum(1.0, t / attack) * np.clip((t[-1] - t) / release, 0.0, 1.0)
    return y * env


def _lowpass(y: np.ndarray, cutoff_hz: float, sr: int) -> np.ndarray:
    """One-pole low-pass: takes the buzz off the square and saw basses."""
    a = np.exp(-2 * np.pi * cutoff_hz / sr)
    return lfilter([1 - a], [1, -a], y)


def _loudness_envelope(mix: np.ndarray) -> np.ndarray:
    """(F,) RMS per ENVELOPE_HOP samples, smoothed over ~0.1 s, scaled to a peak of 1."""
    n_frames = mix.size // ENVELOPE_HOP + 1
    padded = np.zeros(n_frames * ENVELOPE_HOP)
    padded[: mix.size] = mix
    rms = np.sqrt((padded.reshape(n_frames, ENVELOPE_HOP) ** 2).mean(axis=1))
    kernel = np.hanning(9)
    smooth = np.convolve(rms, kernel / kernel.sum(), mode="same")
    return np.clip(smooth / max(smooth.max(), 1e-12), 0.0, 1.0)
