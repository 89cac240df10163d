"""Beat and tempo tracking for music without a known tempo.

The AIST++ recipe (``librosa.beat.beat_track`` on the plain onset envelope, tempo search from
120 BPM) is kept where the AIST tempo prior applies; on recorded songs it takes the wrong tempo
(often 2/3 or 1/2 of it) and, at the right tempo, locks onto off-beats. This tracker:

1. **Envelopes.** A percussive onset envelope: spectral flux of the log mel spectrum after
   harmonic/percussive separation (median filters on the mel spectrogram, so sustained guitars,
   pads and vocals stop masking the drums); and a kick envelope: the rise of the log-compressed
   energy under ``KICK_HZ``, where in most popular music the bass drum marks the beat.
2. **Tempo.** Over 8 s windows the percussive envelope's autocorrelation (peaks at the beat
   period and its multiples: the slower metrical levels) is multiplied by the square root of its
   Fourier magnitude (peaks at the beat rate and its multiples: the faster levels). Only the beat
   level and its octaves are strong in both, so the product suppresses the 2/3 (triplet) and 3/2
   confusions that either one alone makes. A log-normal tempo prior around ``PRIOR_BPM`` (a spread of
   ``PRIOR_OCTAVES`` octaves) picks the metrical level among the octaves.
3. **Local tempo.** The same salience per window, searched within ``LOCAL_RANGE`` of the global
   tempo, gives a tempo curve. If it varies by more than ``TEMPO_CHANGE`` the beats follow it and
   ``TrackedBeats.tempo_varies`` says so; otherwise the period is held constant (a steady song's
   local estimates only add noise).
4. **Beats.** Ellis's dynamic programme (as librosa's, but with a fractional period: rounded to
   whole frames, 135 BPM would be tracked at 133.3) on the sum of the two envelopes, each
   standardised, so the kick weighs as much as all other drums together: it keeps the beat on
   the kick where snare or guitar accents move to the off-beats. The tightness is high: recorded
   pop and rock keep a steady pulse through such sections. A second pass tracks again with the
   period fitted to the first pass's beats (the periodicity's tempo is good to ~0.5 %, the
   beats' to ~0.1 %), and beats are reported a frame early, where the onsets are.
5. **Phase.** Cymbals, an open hi-hat or guitar stabs on every off-beat can outweigh the kick and
   put the beats half a beat off. Over bars of four tracked beats the kick's profile at the beats
   and at their midpoints (``bar_profile``) votes: if both its mean and its strongest position
   are on the midpoints, the beats move half a beat (tracked again, held near the midpoints),
   unless the snare's crack (``SNARE_HZ`` in the percussive part) favours the beats by more than
   ``PHASE_VETO``: a breakbeat's kicks are syncopated, its snare on 2 and 4.

What it cannot tell: which of the beat and the off-beat is "the" beat when the drums are
symmetric about them (a punk/thrash skank beat, kick on the beats and a louder snare on every
off-beat, reads like a breakbeat whose snare is on the beats and kicks on the off-beats); a
double-bass kick on every 16th gives the phase vote nothing to go on; and kicks so loud that they
take the dynamic programme to the off-beats themselves are not voted against.
"""

from __future__ import annotations

from dataclasses import dataclass

import librosa
import numpy as np
import scipy.ndimage

TRACKER_VERSION = "beats-v2"
"""Goes into the music feature cache key: a change to this module must change it."""

PRIOR_BPM = 110.0
"""Centre of the tempo prior: between the AIST tempi (80-135 BPM) and the ~120 BPM that
listeners tap most readily (van Noorden & Moelants' resonance). Measured on synthetic songs, click
tracks and the development songs, 100 BPM halved drum grooves at 140-150 BPM and 120 BPM doubled
songs at 85-95 BPM with busy eighth notes; 110 makes the fewest octave errors of the three."""
PRIOR_OCTAVES = 0.5
"""Spread of the log-normal tempo prior, in octaves. Narrow enough that one metrical level wins
(a beat at 95 over its 190 BPM eighths), wide enough that the music decides between levels half
an octave either side of the centre (78 against 156 BPM)."""
MIN_BPM, MAX_BPM = 40.0, 240.0
TEMPO_GRID_STEPS = 120
"""Tempo candidates per octave (0.58 % apart)."""
WINDOW_S = 8.0
WINDOW_HOP_S = 2.0
LOCAL_RANGE = 0.12
"""The local tempo is searched within +-12 % of the global tempo: drifts and small changes.
Wider, it meets the 4/5 and 5/6 relations of quintuplet and sextuplet riffs (a prog-metal
section at 95 BPM has its strongest periodicity at 76), which are not tempo changes."""
LOCAL_CONFIDENCE = 0.25
"""A window whose salience peak near the global tempo is under this fraction of the median
window's has no local tempo of its own."""
TEMPO_CHANGE = 0.05
"""A local tempo curve whose 10th and 90th percentiles differ by more than this fraction is a
tempo change: followed by the beats and reported."""
REFINE_BEATS = 4
"""Where the tempo varies, the period is refitted over this many beats either side."""
KICK_HZ = 100.0
KICK_COMPRESSION = 100.0
"""log(1 + 100 E / E_99) of the low-band energy E: changes 20 dB under the song's loud kicks
barely count (a bass note's decay, rumble), unlike a flux in dB that weighs every level alike."""
TIGHTNESS = 1600.0
"""Ellis's tightness (librosa's default is 100): penalty weight on log(interval / period)^2."""
ONSET_LATENCY_FRAMES = 1
"""The onset envelopes peak a frame after the onset (the flux from frame t-1 to t sits at t):
measured on synthetic songs with sample-exact beats and on real songs whose reference beats were
aligned to their onsets. Beats are reported that much earlier."""
SNARE_HZ = (1000.0, 4000.0)
"""The band of a snare's crack (its noise burst), in the percussive part. Cymbals reach into it
too, but their energy lies mostly above it."""
PHASE_VETO = 0.5
"""The kick may move the beats half a beat only if the snare band's bar profile does not favour
the tracked beats over their midpoints by more than this (standardised envelope units): a
breakbeat's kicks sit on the off-beats, its snare on the beats."""
HPSS_KERNEL = (31, 9)
"""Median filter lengths (frames in time, mel bands in frequency) of the separation."""
N_MELS = 128


@dataclass(frozen=True)
class TrackedBeats:
    """What the tracker found in one song.

    beats: (B,) float64 beat times in seconds, increasing.
    tempo: the global tempo in BPM, the median of the tracked beat period (0.0 when the audio
        has no onsets to track).
    tempo_times: (K,) float64 centres of the analysis windows, seconds.
    tempo_curve: (K,) float64 local tempo in BPM at ``tempo_times``.
    tempo_varies: True when the local tempo changes by more than ``TEMPO_CHANGE`` (the beats then
        follow ``tempo_curve``).
    """

    beats: np.ndarray
    tempo: float
    tempo_times: np.ndarray
    tempo_curve: np.ndarray
    tempo_varies: bool

    @property
    def tempo_spread(self) -> float:
        """(90th - 10th percentile) / median of the local tempo."""
        return _spread(self.tempo_curve)


def track_beats(y: np.ndarray, sr: int, hop_length: int = 512) -> TrackedBeats:
    """Beats and tempo of mono audio ``y`` (N,) at ``sr`` Hz, analysed at ``hop_length``."""
    y = np.asarray(y, dtype=np.float32)
    if y.ndim != 1:
        raise ValueError(f"track_beats needs mono audio (N,), got shape {y.shape}")
    mel = librosa.feature.melspectrogram(y=y, sr=sr, hop_length=hop_length, n_mels=N_MELS)
    return track_beats_mel(mel, sr, hop_length)


def track_beats_mel(mel: np.ndarray, sr: int, hop_length: int) -> TrackedBeats:
    """As ``track_beats``, from a mel power spectrogram (n_mels, T) of the audio (librosa's
    filters with fmax sr / 2, n_fft 2048): ``dance.music`` has one already."""
    fps = sr / hop_length
    percussive, kick, snare = onset_envelopes(mel, sr, hop_length)
    empty = np.zeros(0)
    if not percussive.any():
        return TrackedBeats(empty, 0.0, empty, empty, False)
    grid = tempo_grid()
    times, acf, dft = windowed_periodicity(percussive, fps, grid)
    prior = np.exp(-0.5 * (np.log2(grid / PRIOR_BPM) / PRIOR_OCTAVES) ** 2)
    tempo = _peak_tempo(grid, acf.mean(axis=0) * np.sqrt(dft.mean(axis=0)) * prior)
    local = _local_tempo(grid, acf * np.sqrt(dft), tempo)
    varies = bool(_spread(local) > TEMPO_CHANGE)
    n = percussive.size
    if varies:
        frame_times = np.arange(n) / fps
        period = fps * 60.0 / np.interp(frame_times, times, local)
    else:
        period = np.full(n, fps * 60.0 / tempo)

    drums = np.maximum(_z(percussive) + _z(kick), 0.0)
    frames = dp_beats(drums, period, TIGHTNESS)
    # The periodicity's tempo is only good to about half a percent (lags of whole frames); held
    # for minutes at this tightness, that error lags the beats by tens of ms until the onsets
    # pull them back. The first pass's beats measure the period far better: track again with it.
    refined = _period_from_beats(frames, period, varies)
    if refined is not None:
        period = refined
        frames = dp_beats(drums, period, TIGHTNESS)
        tempo = fps * 60.0 / float(np.median(period))
    if kick_wants_off_beats(kick, snare, frames):
        # Tracked again rather than moved to the midpoints: held near them by the weights, each
        # beat still settles on its own onset.
        frames = dp_beats(drums * _near(half_beat_later(frames, n), n, float(np.median(period)) / 8), period, TIGHTNESS)
    beat_times = np.maximum(frames - ONSET_LATENCY_FRAMES, 0) / fps
    return TrackedBeats(beats=beat_times, tempo=float(tempo), tempo_times=times,
                        tempo_curve=local, tempo_varies=varies)


def _period_from_beats(frames: np.ndarray, period: np.ndarray, varies: bool) -> np.ndarray | None:
    """(T,) beat period in frames fitted to tracked beat frames (B,): one line through all of
    them for a steady tempo, lines through +-REFINE_BEATS beats where it varies. None with too
    few beats or a fit off by more than LOCAL_RANGE (a first pass gone wrong)."""
    if frames.size < 2 * REFINE_BEATS + 1:
        return None
    # Beat numbers, so that a beat the first pass skipped does not bend the line.
    numbers = np.concatenate([[0], np.cumsum(np.round(np.diff(frames) / period[frames[1:]]))])
    if varies:
        slopes = np.array([np.polyfit(numbers[max(0, i - REFINE_BEATS):i + REFINE_BEATS + 1],
                                      frames[max(0, i - REFINE_BEATS):i + REFINE_BEATS + 1], 1)[0]
                           for i in range(frames.size)])
        fitted = np.interp(np.arange(period.size), frames, slopes)
    else:
        fitted = np.full(period.size, np.polyfit(numbers, frames, 1)[0])
    if np.any(np.abs(np.log(fitted / period)) > np.log1p(LOCAL_RANGE)):
        return None
    return fitted


def onset_envelopes(mel: np.ndarray, sr: int, hop_length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T,) percussive, (T,) kick and (T,) snare onset envelopes of a mel power spectrogram
    (n_mels, T)."""
    _, percussive_mel = librosa.decompose.hpss(mel, kernel_size=HPSS_KERNEL)
    percussive = librosa.onset.onset_strength(S=librosa.power_to_db(percussive_mel), sr=sr,
                                              hop_length=hop_length)
    centres = librosa.mel_frequencies(n_mels=mel.shape[0] + 2, fmax=sr / 2)[1:-1]
    # The rise of the summed energy, not the mean flux per band: a kick moves all the low bands
    # at once, while a bass line moving from one band to the next only shifts energy between them.
    kick = _band_rise(mel[centres < KICK_HZ].sum(axis=0))
    # The snare's crack in the percussive part: guitars and vocals, sustained, stay out of it.
    snare = _band_rise(percussive_mel[(centres >= SNARE_HZ[0]) & (centres < SNARE_HZ[1])].sum(axis=0))
    return percussive[:mel.shape[1]], kick, snare


def _band_rise(energy: np.ndarray) -> np.ndarray:
    """(T,) rise of the log-compressed band energy (T,): log(1 + 100 E / E_99), half-wave
    rectified first difference."""
    level = np.log1p(KICK_COMPRESSION * energy / max(float(np.percentile(energy, 99)), 1e-12))
    return np.maximum(np.diff(level, prepend=level[:1]), 0.0)


def bar_profile(envelope: np.ndarray, frames: np.ndarray, beats_per_bar: int = 4) -> np.ndarray:
    """(2 * beats_per_bar,) mean of the standardised ``envelope`` (T,) at each beat and each
    midpoint between beats, bar by bar, from beat frames (B,): even entries are the beats, odd
    ones the half-beats after them. Each value is the envelope's maximum within a frame, so that
    an onset one frame off still counts. Zeros with under one bar of beats."""
    usable = (frames.size - 1) // beats_per_bar * beats_per_bar
    if usable < beats_per_bar:
        return np.zeros(2 * beats_per_bar)
    local = scipy.ndimage.maximum_filter1d(_z(envelope), 3)
    beats = frames[:usable + 1].astype(np.float64)
    positions = np.stack([beats[:-1], 0.5 * (beats[1:] + beats[:-1])], axis=1).reshape(-1)
    at = np.clip(np.round(positions).astype(np.int64), 0, envelope.size - 1)
    return local[at].reshape(-1, 2 * beats_per_bar).mean(axis=0)


def kick_wants_off_beats(kick: np.ndarray, snare: np.ndarray, frames: np.ndarray) -> bool:
    """Whether the beat frames (B,) sit half a beat off the kick (T,) and the snare (T,) does not
    hold them there.

    The beats are tracked on all the drums; where cymbals, guitar stabs or an open hi-hat accent
    the off-beats, that puts them half a beat off. The kick marks the beat in most popular music,
    its strongest hit on the downbeat. So the kick votes for the midpoints when, over the bar
    profile, both its mean and its strongest position are on the midpoints rather than the beats
    (a breakbeat's kicks are mostly off-beat, but its strongest, the downbeat, is on the beat).
    A snare crack that favours the tracked beats by more than ``PHASE_VETO`` (a backbeat on 2
    and 4) keeps them: there the kick is syncopated, not the beats misplaced."""
    profile = bar_profile(kick, frames)
    on, off = profile[::2], profile[1::2]
    if max(on.mean() - off.mean(), on.max() - off.max()) >= 0.0:
        return False
    crack = bar_profile(snare, frames)
    return bool(crack[::2].mean() - crack[1::2].mean() <= PHASE_VETO)


def half_beat_later(frames: np.ndarray, n: int) -> np.ndarray:
    """(B,) int64 frames half-way between consecutive beat frames (B,), the last one half a beat
    after the last beat; those from ``n`` on dropped."""
    middle = np.round(0.5 * (frames[1:] + frames[:-1])).astype(np.int64)
    last = 2 * frames[-1] - middle[-1] if middle.size else frames[-1]
    later = np.append(middle, last)
    return later[later < n]


def _near(frames: np.ndarray, n: int, width: float) -> np.ndarray:
    """(n,) weights in 0..1: a Gaussian of ``width`` frames around the nearest of ``frames``
    (B,), increasing. The dynamic programme on the drums times this keeps to these frames while
    it settles each beat on its onset."""
    t = np.arange(n)
    i = np.clip(np.searchsorted(frames, t), 1, max(frames.size - 1, 1))
    nearest = np.minimum(np.abs(t - frames[i - 1]), np.abs(t - frames[np.minimum(i, frames.size - 1)]))
    return np.exp(-0.5 * (nearest / max(width, 1.0)) ** 2)


def tempo_grid() -> np.ndarray:
    """(G,) candidate tempi in BPM, log-spaced from MIN_BPM to MAX_BPM."""
    octaves = np.log2(MAX_BPM / MIN_BPM)
    return MIN_BPM * 2.0 ** (np.arange(int(octaves * TEMPO_GRID_STEPS) + 1) / TEMPO_GRID_STEPS)


def windowed_periodicity(envelope: np.ndarray, fps: float,
                         grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Periodicity of ``envelope`` (T,) per window at the tempi ``grid`` (G,): (K,) window
    centres in seconds, (K, G) autocorrelation (normalised by the window's energy, negative
    values cut to 0) and (K, G) Fourier magnitude."""
    # Loudness changes slower than a second are not beats; without this the autocorrelation
    # of a crescendo favours the longest lags.
    x = np.maximum(envelope - scipy.ndimage.uniform_filter1d(envelope, int(fps)), 0.0)
    width = int(round(WINDOW_S * fps))
    hop = int(round(WINDOW_HOP_S * fps))
    if x.size < width:
        x = np.pad(x, (0, width - x.size))
    starts = np.arange(0, x.size - width + 1, hop)
    windows = np.lib.stride_tricks.sliding_window_view(x, width)[starts]
    windows = windows - windows.mean(axis=1, keepdims=True)

    spectrum = np.fft.rfft(windows, n=2 * width, axis=1)
    acf = np.fft.irfft(np.abs(spectrum) ** 2, axis=1)[:, :width]
    acf = acf / np.maximum(acf[:, :1], 1e-12)
    lags = fps * 60.0 / grid
    acf_at = np.maximum(np.stack([np.interp(lags, np.arange(width), a) for a in acf]), 0.0)

    # The Fourier magnitude at exactly the candidate tempi, not at the FFT's bins.
    n = np.arange(width)
    basis = np.exp(-2j * np.pi * np.outer(grid / 60.0 / fps, n)) * np.hanning(width)
    dft_at = np.abs(windows @ basis.T)
    return (starts + width / 2) / fps, acf_at, dft_at


def _local_tempo(grid: np.ndarray, salience: np.ndarray, tempo: float) -> np.ndarray:
    """(K,) tempo per window from its salience (K, G), searched near the global ``tempo``.
    Windows without a clear pulse there (breaks, drum-less verses) take the global tempo."""
    near = np.abs(np.log(grid / tempo)) <= np.log1p(LOCAL_RANGE)
    peaks = salience[:, near].max(axis=1)
    typical = np.median(peaks) if peaks.size else 0.0
    local = np.full(peaks.size, tempo)
    for k in np.flatnonzero(peaks > LOCAL_CONFIDENCE * typical):
        local[k] = _peak_tempo(grid[near], salience[k, near])
    return scipy.ndimage.median_filter(local, size=3, mode="nearest")


def _spread(curve: np.ndarray) -> float:
    """(90th - 10th percentile) / median of a tempo curve (K,); 0.0 for an empty one."""
    if curve.size == 0:
        return 0.0
    lo, mid, hi = np.percentile(curve, [10, 50, 90])
    return float((hi - lo) / mid)


def dp_beats(envelope: np.ndarray, period: np.ndarray, tightness: float) -> np.ndarray:
    """Ellis's beat tracking by dynamic programming: (B,) int64 beat frames of ``envelope`` (T,)
    for a beat period of ``period`` (T,) frames (fractional) at each frame."""
    n = envelope.size
    onset = envelope / max(float(envelope.std()), 1e-12)
    p0 = float(np.median(period))
    # librosa's local score: the onsets smoothed by a Gaussian of a 32nd of the period.
    half = int(p0)
    local = np.convolve(onset, np.exp(-0.5 * (np.arange(-half, half + 1) * 32.0 / p0) ** 2), "same")
    cumulative = local.copy()
    backlink = np.full(n, -1, dtype=np.int64)
    for t in range(n):
        p = period[t]
        first, last = max(0, t - int(round(2 * p))), t - int(round(p / 2))
        if last < first:
            continue
        previous = np.arange(first, last + 1)
        score = cumulative[first:last + 1] - tightness * np.log((t - previous) / p) ** 2
        best = int(np.argmax(score))
        if score[best] > 0:
            cumulative[t] += score[best]
            backlink[t] = previous[best]
    end = max(0, n - int(round(period[-1])))
    t = end + int(np.argmax(cumulative[end:]))
    beats = [t]
    while backlink[t] >= 0:
        t = int(backlink[t])
        beats.append(t)
    beats = np.array(beats[::-1], dtype=np.int64)
    # As librosa's trim: drop leading and trailing beats on near-silence (intros, fade-outs).
    strong = np.flatnonzero(local[beats] >= 0.5 * np.sqrt(np.mean(local[beats] ** 2)))
    return beats[strong[0]:strong[-1] + 1] if strong.size else beats


def _peak_tempo(grid: np.ndarray, salience: np.ndarray) -> float:
    """The tempo at the maximum of ``salience`` (G,), refined by a parabola through its
    neighbours on the log-tempo grid."""
    i = int(np.argmax(salience))
    if 0 < i < grid.size - 1:
        a, b, c = salience[i - 1:i + 2]
        denominator = a - 2 * b + c
        if denominator < 0:
            shift = 0.5 * (a - c) / denominator
            return float(grid[i] * (grid[i + 1] / grid[i]) ** shift)
    return float(grid[i])


def _z(x: np.ndarray) -> np.ndarray:
    """Zero mean and unit variance, so that envelopes of different scales weigh alike."""
    return (x - x.mean()) / max(float(x.std()), 1e-12)
