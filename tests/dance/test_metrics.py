"""dance.metrics against hand-worked values (and a brute-force matching as a second method)."""

import itertools
import math

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_bipartite_matching

from dance.metrics import beat_align_score, beat_f1, kinematic_beats, kinematic_speed, motion_music_scores, note_frames
from dance.music import N_FEATURES, MusicFeatures


def _track(beats, peaks=(), bpm=120.0, frames=1200):
    return MusicFeatures(features=np.zeros((frames, N_FEATURES), np.float32), beats=beats,
                         peaks=peaks, bpm=bpm, source="hand-made")


# --- kinematic speed and beats -------------------------------------------------------------

def test_speed_sums_velocity_norms_over_joints_in_units_per_second():
    t = np.arange(20, dtype=float)
    x = np.zeros((20, 2, 2))
    x[:, 0, 0] = t  # joint 0: 1 px per frame along x
    x[:, 1, 0] = 3 * t  # joint 1: (3, 4) px per frame, norm 5
    x[:, 1, 1] = 4 * t
    np.testing.assert_allclose(kinematic_speed(x), np.full(20, (1 + 5) * 60.0))


def test_speed_of_a_still_or_one_frame_motion_is_zero():
    np.testing.assert_array_equal(kinematic_speed(np.ones((5, 3, 2))), np.zeros(5))
    np.testing.assert_array_equal(kinematic_speed(np.ones((1, 3, 2))), np.zeros(1))


@pytest.mark.parametrize("bad", [np.zeros((10, 2)), np.zeros((2, 3, 4, 5))])
def test_speed_rejects_wrong_shapes(bad):
    with pytest.raises(ValueError, match=r"\(T, J, D\)"):
        kinematic_speed(bad)


def test_beats_are_the_speed_minima_of_an_oscillating_joint():
    # x = sin(2 pi t / 40): the velocity cos(2 pi t / 40) is zero at t = 10, 30, 50, ...
    t = np.arange(200)
    x = np.zeros((200, 1, 2))
    x[:, 0, 0] = np.sin(2 * np.pi * t / 40)
    np.testing.assert_array_equal(kinematic_beats(x), np.arange(10, 200, 20))


def test_beats_on_a_speed_curve_need_order_frames_of_higher_speed_each_side():
    speed = np.ones(100)
    speed[30] = 0.0  # a clear minimum
    speed[60], speed[66] = 0.2, 0.5  # 6 frames apart: only the deeper one is a beat at order 10
    speed[85] = 0.1  # the nearest lower value is 25 frames away: a beat
    np.testing.assert_array_equal(kinematic_beats(speed), [30, 60, 85])
    # With order 3 the shallower dip at 66 is a minimum of its own neighbourhood too.
    np.testing.assert_array_equal(kinematic_beats(speed, order=3), [30, 60, 66, 85])


def test_a_still_agent_and_a_constant_speed_have_no_beats():
    assert kinematic_beats(np.zeros((300, 4, 2))).size == 0
    assert kinematic_beats(np.full(300, 2.5)).size == 0
    # Uniform motion far from the origin: the positions carry float rounding, so the raw speed
    # wobbles by ~1e-10 and has dozens of strict local minima; none of them is a beat.
    t = np.arange(600)[:, None, None]
    directions = np.random.default_rng(0).standard_normal((1, 5, 2))
    uniform = 1e4 + 0.1 * t * directions
    assert kinematic_beats(uniform).size == 0
    assert kinematic_beats(np.zeros(0)).size == 0


# --- BeatAlign ------------------------------------------------------------------------------

def test_beat_align_hand_worked():
    # distances 0 and 3 frames, sigma 3: (exp(0) + exp(-9/18)) / 2
    assert beat_align_score([10, 20], [10, 23]) == pytest.approx((1 + math.exp(-0.5)) / 2)
    # It averages over kinematic beats: one motion beat 6 frames from the nearest music beat.
    assert beat_align_score([16], [10, 40, 70]) == pytest.approx(math.exp(-36 / 18))
    assert beat_align_score([16], [10], sigma=6.0) == pytest.approx(math.exp(-36 / 72))


def test_beat_align_is_zero_without_beats_on_either_side():
    assert beat_align_score([], [10, 20]) == 0.0
    assert beat_align_score([10, 20], []) == 0.0
    assert beat_align_score([], []) == 0.0


def test_three_times_as_many_kinematic_beats_score_lower_than_on_the_beat():
    # Music at 60 BPM: a beat every 60 frames. One agent dips its speed on every beat, the
    # other three times per beat (every 20 frames).
    t = np.arange(1200)
    music = np.arange(0, 1200, 60)
    on_beat = np.zeros((1200, 1, 1))
    on_beat[:, 0, 0] = np.sin(2 * np.pi * t / 120)  # velocity zero at t = 30 + 60k
    triple = np.zeros((1200, 1, 1))
    triple[:, 0, 0] = np.sin(2 * np.pi * t / 40)  # velocity zero at t = 10 + 20k

    on_beats, triple_beats = kinematic_beats(on_beat), kinematic_beats(triple)
    np.testing.assert_array_equal(on_beats, np.arange(30, 1200, 60))
    np.testing.assert_array_equal(triple_beats, np.arange(10, 1200, 20))
    # Shift the music so that the on-beat agent is exactly on it.
    music = music + 30
    assert beat_align_score(on_beats, music) == pytest.approx(1.0)
    # The triple agent: one beat in three on the music, two 20 frames off.
    expected = (1 + 2 * math.exp(-400 / 18)) / 3
    assert beat_align_score(triple_beats, music) == pytest.approx(expected, rel=1e-6)
    assert beat_align_score(triple_beats, music) < beat_align_score(on_beats, music)


# --- F1 at a tolerance ----------------------------------------------------------------------

def test_f1_hand_worked():
    # motion 0,1,2,30 vs music 1,31, tolerance 2: every motion beat is within 1 frame of a music
    # beat, and both music beats can be paired (1 with one of 0/1/2, 31 with 30).
    assert beat_f1([0, 1, 2, 30], [1, 31], 2) == pytest.approx((1.0, 1.0, 1.0))
    # motion 5, 50 vs music 6, 20, 48, tolerance 3: 5 and 50 hit; music 20 is missed.
    p, r, f = beat_f1([5, 50], [6, 20, 48], 3)
    assert (p, r) == pytest.approx((1.0, 2 / 3))
    assert f == pytest.approx(2 * 1.0 * (2 / 3) / (1 + 2 / 3))


def test_recall_counts_each_music_beat_at_most_once():
    # Three kinematic beats crowd around music beat 11; music beat 40 has none near it.
    p, r, f = beat_f1([10, 11, 12], [11, 40], 3)
    assert p == 1.0  # all three have a music beat within 3 frames
    assert r == 0.5  # but they cover one music beat, not three
    assert f == pytest.approx(2 * 0.5 / 1.5)


def test_recall_uses_the_largest_one_to_one_pairing():
    # Tolerance 16: 29-15 is the closest pair, but taking it would leave 0 and 44 unpaired.
    # Pairing 0-15 and 29-44 covers both music beats.
    assert beat_f1([0, 29], [15, 44], 16) == pytest.approx((1.0, 1.0, 1.0))


def test_tolerance_is_strict():
    assert beat_f1([13], [10], 3) == (0.0, 0.0, 0.0)
    assert beat_f1([12], [10], 3) == (1.0, 1.0, 1.0)


def test_f1_without_beats_is_zero():
    assert beat_f1([], [1, 2], 5) == (0.0, 0.0, 0.0)
    assert beat_f1([1, 2], [], 5) == (0.0, 0.0, 0.0)


def _brute_force_matching(a, b, tol):
    edges = np.array([[abs(x - y) < tol for y in b] for x in a], dtype=np.int8)
    if edges.size == 0:
        return 0
    return int((maximum_bipartite_matching(csr_matrix(edges), perm_type="column") >= 0).sum())


def test_recall_agrees_with_a_general_bipartite_matching():
    rng = np.random.default_rng(0)
    for _ in range(200):
        motion = np.unique(rng.integers(0, 200, size=rng.integers(1, 25)))
        music = np.unique(rng.integers(0, 200, size=rng.integers(1, 25)))
        tol = float(rng.choice([1.875, 3.75, 7.5, 15.0]))
        expected = _brute_force_matching(motion, music, tol) / music.size
        assert beat_f1(motion, music, tol)[1] == pytest.approx(expected)


# --- scores per note length -----------------------------------------------------------------

def test_note_lengths_at_120_bpm_and_60_fps():
    assert note_frames(120, 1 / 4) == pytest.approx(7.5)  # 1/16 note
    assert note_frames(120, 1 / 8) == pytest.approx(3.75)  # 1/32
    assert note_frames(120, 1 / 16) == pytest.approx(1.875)  # 1/64
    assert note_frames(90, 1 / 4, fps=30) == pytest.approx(5.0)


@pytest.mark.parametrize("offset, f1_16, f1_32, f1_64", [
    (0, 1.0, 1.0, 1.0),
    (1, 1.0, 1.0, 1.0),  # 1 < 1.875
    (2, 1.0, 1.0, 0.0),  # 2 >= 1.875
    (3, 1.0, 1.0, 0.0),  # 3 < 3.75
    (4, 1.0, 0.0, 0.0),
    (7, 1.0, 0.0, 0.0),  # 7 < 7.5
    (8, 0.0, 0.0, 0.0),
])
def test_scores_switch_at_the_note_lengths_of_120_bpm(offset, f1_16, f1_32, f1_64):
    music_beats = np.arange(60, 1200, 30)  # 120 BPM at 60 FPS
    scores = motion_music_scores(music_beats + offset, _track(music_beats))
    assert scores["beat"]["f1_16"] == f1_16
    assert scores["beat"]["f1_32"] == f1_32
    assert scores["beat"]["f1_64"] == f1_64
    assert scores["beat"]["align"] == pytest.approx(math.exp(-offset ** 2 / 18))


def test_peak_scores_use_the_onset_peaks():
    beats = np.arange(60, 1200, 30)
    peaks = np.arange(75, 1200, 30)  # the off-beat 8ths
    scores = motion_music_scores(peaks, _track(beats, peaks))
    assert scores["peak"] == pytest.approx({"f1_16": 1.0, "f1_32": 1.0, "f1_64": 1.0,
                                            "align": 1.0})
    # 15 frames from every beat: no F1 hit at 1/16 (7.5 frames), and exp(-225/18) align.
    assert scores["beat"]["f1_16"] == 0.0
    assert scores["beat"]["align"] == pytest.approx(math.exp(-225 / 18))


def test_empty_and_beatless_inputs_give_zeros_not_nan():
    zeros = {"f1_16": 0.0, "f1_32": 0.0, "f1_64": 0.0, "align": 0.0}
    beats = np.arange(0, 600, 30)
    still = kinematic_beats(np.zeros((600, 3, 2)))
    for scores in (motion_music_scores([], _track(beats)),
                   motion_music_scores(beats, _track([])),
                   motion_music_scores(still, _track(beats))):
        assert scores == {"beat": zeros, "peak": zeros}


def test_a_track_without_tempo_has_alignment_but_no_f1():
    scores = motion_music_scores(np.arange(0, 600, 30), _track(np.arange(0, 600, 30), bpm=0.0))
    assert scores["beat"] == {"f1_16": 0.0, "f1_32": 0.0, "f1_64": 0.0, "align": 1.0}


def test_order_and_duplicates_of_beats_do_not_matter():
    motion, music = [30, 0, 30, 61], [60, 0, 30]
    for perm in itertools.permutations(motion):
        assert beat_f1(list(perm), music, 2) == beat_f1([0, 30, 61], [0, 30, 60], 2)
