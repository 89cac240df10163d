"""dance.beats on audio made here with known beats: drum grooves at known tempos (one above 160
BPM), a 3-3-2 riff that invites a tempo of 2/3, a tempo change, synthetic songs; and its dynamic
programme on an impulse train of a fractional period."""

import mir_eval
import numpy as np
import pytest

from dance import beats
from dance.beats import TEMPO_CHANGE, dp_beats, track_beats
from dance.data.synth_music import synth_track
from dance.music import SR

TEMPO_TOLERANCE = 0.04
HIT_SAMPLES = int(0.15 * SR)


def _f_measure(truth, estimate):
    """mir_eval's F-measure (+-70 ms) after its 5 s trim, as the benchmark scores."""
    return mir_eval.beat.f_measure(mir_eval.beat.trim_beats(np.asarray(truth, float)),
                                   mir_eval.beat.trim_beats(np.asarray(estimate, float)))


def _drums(seed):
    """Kick (a pitch-swept sine with a beater click), snare and closed hat, HIT_SAMPLES long."""
    rng = np.random.default_rng(seed)
    t = np.arange(HIT_SAMPLES) / SR
    kick = np.sin(2 * np.pi * (45 * t + 2 * (1 - np.exp(-t * 40)))) * np.exp(-t * 18)
    click = int(0.004 * SR)
    kick[:click] += 0.5 * rng.standard_normal(click)
    snare = (0.6 * rng.standard_normal(t.size) + 0.5 * np.sin(2 * np.pi * 185 * t)) * np.exp(-t * 25)
    hat = 0.25 * np.diff(rng.standard_normal(t.size + 1)) * np.exp(-t * 90)
    chug = 0.6 * np.sign(np.sin(2 * np.pi * 82 * t)) * np.exp(-t * 12)
    return {"kick": kick, "snare": snare, "hat": hat, "chug": chug}


def _render(seconds, hits):
    """Mono float32 audio of ``seconds`` with (time s, sound, gain) hits, peak 0.5."""
    y = np.zeros(int(seconds * SR))
    for at, sound, gain in hits:
        i = int(round(at * SR))
        segment = y[i:i + sound.size]
        segment += gain * sound[:segment.size]
    return (0.5 * y / np.abs(y).max()).astype(np.float32)


def groove(beat_times, seconds, seed=0):
    """The rock beat on ``beat_times``: kick on beats 1 and 3, snare on 2 and 4, hats on every
    eighth (the second eighth half-way to the next beat)."""
    kit = _drums(seed)
    hits = []
    for k, (beat, after) in enumerate(zip(beat_times, np.append(beat_times[1:], np.inf))):
        period = (after - beat) if np.isfinite(after) else beat_times[-1] - beat_times[-2]
        hits += [(beat, kit["kick" if k % 2 == 0 else "snare"], 1.0), (beat, kit["hat"], 1.0),
                 (beat + period / 2, kit["hat"], 0.7)]
    return _render(seconds, hits)


def riff(bpm, seconds, seed=0):
    """A 3-3-2 riff: kick and a low guitar chug on beats 1, 2.5 and 4 of every bar (every three
    eighths, then two), snare on 2 and 4, hats on the eighths. Its strongest onsets are 1.5 beats
    apart, the spacing of a beat at 2/3 of the tempo."""
    kit = _drums(seed)
    period = 60.0 / bpm
    beat_times = np.arange(0.3, seconds - 0.3, period)
    hits = []
    for k, beat in enumerate(beat_times):
        hits += [(beat, kit["hat"], 1.0), (beat + period / 2, kit["hat"], 0.7)]
        if k % 2 == 1:
            hits.append((beat, kit["snare"], 0.8))
    for bar in beat_times[::4]:
        for offset in (0.0, 1.5, 3.0):
            hits += [(bar + offset * period, kit["kick"], 1.2), (bar + offset * period, kit["chug"], 1.0)]
    return _render(seconds, hits), beat_times


def steady(bpm, seconds):
    return np.arange(0.3, seconds - 0.3, 60.0 / bpm)


# --- the dynamic programme ------------------------------------------------------------------

def test_dp_finds_a_pulse_of_fractional_period_among_off_beats():
    # 135 BPM at 60 FPS: 26.67 frames a beat. Weaker onsets half-way between the beats and noise
    # everywhere: the programme must keep to the strong pulse, one beat for each.
    rng = np.random.default_rng(0)
    period = 60 * 60 / 135
    grid = np.arange(10.0, 3590.0, period)
    envelope = 0.05 * rng.random(3600)
    envelope[np.round(grid).astype(int)] += 1.0
    envelope[np.round(grid[:-1] + period / 2).astype(int)] += 0.6
    found = dp_beats(envelope, np.full(envelope.size, period), beats.TIGHTNESS)
    assert found.dtype == np.int64
    assert found.size == grid.size
    np.testing.assert_allclose(found, grid, atol=0.51)


# --- tempo and beats ------------------------------------------------------------------------

@pytest.mark.parametrize("bpm", [90.0, 128.0, 150.0])
def test_rock_beat_tempo_and_beats(bpm):
    truth = steady(bpm, 20.0)
    tracked = track_beats(groove(truth, 20.0), SR)
    assert tracked.tempo == pytest.approx(bpm, rel=TEMPO_TOLERANCE)
    assert _f_measure(truth, tracked.beats) >= 0.95
    assert not tracked.tempo_varies


def test_above_160_bpm_the_beat_or_half_of_it():
    bpm = 176.0
    truth = steady(bpm, 20.0)
    tracked = track_beats(groove(truth, 20.0), SR)
    level = 1 if tracked.tempo == pytest.approx(bpm, rel=TEMPO_TOLERANCE) else 2
    assert tracked.tempo == pytest.approx(bpm / level, rel=TEMPO_TOLERANCE)
    # At half time the beats are every other true beat, of either parity.
    assert max(_f_measure(truth[parity::level], tracked.beats) for parity in range(level)) >= 0.95


@pytest.mark.parametrize("bpm", [140.0, 160.0])
def test_a_332_riff_does_not_pull_the_tempo_to_two_thirds(bpm):
    y, truth = riff(bpm, 20.0)
    tracked = track_beats(y, SR)
    octaves = np.log2(tracked.tempo / bpm)
    # The beat or an octave of it (a metrical level), never 2/3 or 3/2 of it (a wrong tempo).
    assert abs(octaves - round(octaves)) <= np.log2(1 + TEMPO_TOLERANCE), tracked.tempo
    if round(octaves) == 0:
        assert _f_measure(truth, tracked.beats) >= 0.95


def test_a_tempo_change_is_followed_and_reported():
    first = np.arange(0.3, 20.0, 60.0 / 100.0)
    second = np.arange(first[-1] + 60.0 / 110.0, 39.7, 60.0 / 110.0)
    truth = np.concatenate([first, second])
    tracked = track_beats(groove(truth, 40.0), SR)
    assert tracked.tempo_varies
    assert tracked.tempo_spread > TEMPO_CHANGE
    assert tracked.tempo_curve[0] == pytest.approx(100.0, rel=0.02)
    assert tracked.tempo_curve[-1] == pytest.approx(110.0, rel=0.02)
    assert tracked.tempo_times.shape == tracked.tempo_curve.shape
    assert _f_measure(truth, tracked.beats) >= 0.95


@pytest.mark.parametrize("bpm, genre", [(84.0, "JB"), (118.0, "PO"), (136.0, "HO")])
def test_synthetic_songs_at_their_true_tempo_and_beats(tmp_path, bpm, genre):
    import soundfile as sf

    track = synth_track(tmp_path / "song_01.wav", bpm=bpm, genre=genre, seconds=20, seed=11)
    y, _ = sf.read(track.path, dtype="float32")
    tracked = track_beats(y, SR)
    assert tracked.tempo == pytest.approx(bpm, rel=TEMPO_TOLERANCE)
    assert _f_measure(track.beat_times, tracked.beats) >= 0.9


def test_beats_are_increasing_seconds_inside_the_audio():
    y = groove(steady(120.0, 12.0), 12.0)
    tracked = track_beats(y, SR)
    assert tracked.beats.dtype == np.float64 and tracked.beats.ndim == 1
    assert np.all(np.diff(tracked.beats) > 0)
    assert 0.0 <= tracked.beats[0] and tracked.beats[-1] <= y.size / SR


def test_silence_has_no_beats_and_no_tempo():
    tracked = track_beats(np.zeros(3 * SR, dtype=np.float32), SR)
    assert tracked.tempo == 0.0 and tracked.beats.size == 0 and not tracked.tempo_varies


def test_only_mono_audio():
    with pytest.raises(ValueError, match=r"mono audio \(N,\)"):
        track_beats(np.zeros((2, SR), dtype=np.float32), SR)


# --- the phase: beat or off-beat ------------------------------------------------------------

KICK_GAIN = 0.5


def backbeat_with_off_beat_kicks(bpm, seconds, seed=0):
    """Snare on 2 and 4, an accented hat on every beat, and every kick, softer, on an off-beat
    (after 1 and after 3): the kick alone would put the beats half a beat late; the snare's
    backbeat holds them."""
    kit = _drums(seed)
    period = 60.0 / bpm
    beat_times = steady(bpm, seconds)
    hits = []
    for k, beat in enumerate(beat_times):
        hits.append((beat, kit["hat"], 2.0))
        hits.append((beat, kit["snare"], 1.0) if k % 2 == 1 else (beat + period / 2, kit["kick"], KICK_GAIN))
    return _render(seconds, hits), beat_times


def test_a_backbeat_keeps_the_beats_when_the_kicks_are_off_beat():
    # At 140 BPM the drums put the beats on the snare and hats; the kick votes for the off-beats
    # and the snare's crack must overrule it. (At 100 BPM these loud kicks take the programme
    # itself to the off-beats, before any vote: a limit, not this check.)
    bpm = 140.0
    y, truth = backbeat_with_off_beat_kicks(bpm, 20.0)
    tracked = track_beats(y, SR)
    assert tracked.tempo == pytest.approx(bpm, rel=TEMPO_TOLERANCE)
    assert _f_measure(truth, tracked.beats) >= 0.9


def test_bar_profile_of_an_impulse_on_each_downbeat():
    # An impulse on the first beat of every 4-beat bar, beats every 20 frames: the standardised
    # envelope is (1 - m) / s there and -m / s everywhere else (m, s its mean and deviation).
    n, period = 1600, 20
    frames = np.arange(0, n, period)
    envelope = np.zeros(n)
    envelope[frames[::4]] = 1.0
    m, s = envelope.mean(), envelope.std()
    profile = beats.bar_profile(envelope, frames)
    expected = np.full(8, -m / s)
    expected[0] = (1 - m) / s
    np.testing.assert_allclose(profile, expected)


def test_half_beat_later_is_the_midpoints_and_one_after_the_last_beat():
    frames = np.array([10, 30, 50, 72])
    np.testing.assert_array_equal(beats.half_beat_later(frames, 100), [20, 40, 61, 83])
    np.testing.assert_array_equal(beats.half_beat_later(frames, 83), [20, 40, 61])


BEAT = 24  # frames per beat in the envelopes below


def _impulses(n, at):
    envelope = np.zeros(n)
    envelope[np.asarray(at, dtype=np.int64)] = 1.0
    return envelope


@pytest.mark.parametrize("kick_at, snare_at, moves", [
    ("beats", None, False),             # the kick on the beats: they stay
    ("half", None, True),               # the kick only half-way between them: half a beat off
    ("half", "backbeat", False),        # a snare on every other beat holds them (a breakbeat)
    ("half", "half", True),             # a snare on the off-beats too (a skank beat): the kick
])
def test_the_kick_moves_the_beats_half_a_beat_unless_a_backbeat_holds_them(kick_at, snare_at, moves):
    n = 100 * BEAT
    frames = np.arange(BEAT, n - BEAT, BEAT)
    places = {"beats": frames, "half": frames[:-1] + BEAT // 2, "backbeat": frames[1::2], None: []}
    kick, snare = _impulses(n, places[kick_at]), _impulses(n, places[snare_at])
    assert beats.kick_wants_off_beats(kick, snare, frames) is moves
