import dataclasses

import cv2
import numpy as np
import pytest

from dance.data import synth_dancer as sd
from dance.metrics import kinematic_beats, kinematic_speed

FPS = 60
BPM = 120
BEATS = np.arange(0, 20, 60 / BPM)  # a beat every 30 frames, beat 0 at t = 0 as synth_music does
N = 20 * FPS


def _dancer(seed=0, **changes):
    dancer = sd.random_dancer(np.random.default_rng(seed), 128, 128)
    return dataclasses.replace(dancer, **changes)


def _loud(t):
    return np.ones_like(np.asarray(t, dtype=float))


@pytest.mark.parametrize("genre", sd.GENRE_MOVES)
def test_speed_minima_fall_on_beats(genre):
    joints = sd.dance(BEATS, np.full(len(BEATS), 0.8), _loud, genre, _dancer(off_beat_rate=0.0), N)
    found = kinematic_beats(joints)
    beat_frames = BEATS * FPS
    distance = np.abs(found[:, None] - beat_frames[None]).min(axis=1)
    assert np.all(distance <= 2), (genre, found[distance > 2])  # timing jitter is ~0.6 frames
    # Nearly every beat after the first (the dance starts from rest) carries a minimum.
    assert len(found) >= 0.9 * (len(BEATS) - 2)


def test_off_beat_phrases_add_minima_between_beats():
    joints = sd.dance(BEATS, np.full(len(BEATS), 0.8), _loud, "PO", _dancer(off_beat_rate=1.0), N)
    found = kinematic_beats(joints)
    half_beats = (BEATS[:-1] + 0.5 * 60 / BPM) * FPS  # midway between beats
    on_half = np.abs(found[:, None] - half_beats[None]).min(axis=1) <= 2
    assert on_half.sum() >= 0.8 * (len(BEATS) - 2)


def test_louder_music_moves_more():
    quiet_then_loud = lambda t: np.where(np.asarray(t) < 10.0, 0.1, 1.0)
    joints = sd.dance(BEATS, np.full(len(BEATS), 0.8), quiet_then_loud, "KR", _dancer(off_beat_rate=0.0), N)
    speed = kinematic_speed(joints)
    quiet, loud = speed[60:570].mean(), speed[660:1170].mean()
    # Amplitude is 0.3 + 0.7 * loudness: 0.37 vs 1.0 of the same moves.
    assert loud > 2.0 * quiet


def test_rest_pose_is_upright_and_limbs_keep_their_lengths():
    dancer = _dancer(3)
    rng = np.random.default_rng(0)
    poses = sd.REST + rng.uniform(-1.5, 1.5, (50, sd.N_POSE))
    j = sd.pose_joints(poses, dancer)
    idx = {n: i for i, n in enumerate(sd.JOINTS)}
    length = lambda a, b: np.linalg.norm(j[:, idx[a]] - j[:, idx[b]], axis=1)
    for side in "lr":
        np.testing.assert_allclose(length(f"{side}_shoulder", f"{side}_elbow"), dancer.upper_arm, rtol=1e-5)
        np.testing.assert_allclose(length(f"{side}_elbow", f"{side}_wrist"), dancer.lower_arm, rtol=1e-5)
        np.testing.assert_allclose(length(f"{side}_hip", f"{side}_knee"), dancer.thigh, rtol=1e-5)
        np.testing.assert_allclose(length(f"{side}_knee", f"{side}_ankle"), dancer.shin, rtol=1e-5)
    np.testing.assert_allclose(length("neck", "pelvis"), dancer.torso, rtol=1e-5)
    rest = sd.pose_joints(sd.REST[None], dancer)[0]
    assert rest[idx["head"], 1] < rest[idx["neck"], 1] < rest[idx["pelvis"], 1] < rest[idx["l_knee"], 1]
    np.testing.assert_allclose(rest[idx["pelvis"]], dancer.centre, atol=1e-4)


@pytest.mark.parametrize("seed", range(8))
def test_random_dancers_stay_in_frame(seed):
    dancer = _dancer(seed)
    joints = sd.dance(BEATS, np.ones(len(BEATS)), _loud, "BR", dancer, N)
    assert np.all(joints[..., 0] > -0.1 * 128) and np.all(joints[..., 0] < 1.1 * 128)
    assert np.all(joints[..., 1] > 0) and np.all(joints[..., 1] < 128 * 1.05)


def test_dancers_differ_in_body_and_looks():
    dancers = [_dancer(s) for s in range(6)]
    assert len({d.shirt for d in dancers}) == 6
    assert np.std([d.torso for d in dancers]) > 1.0
    assert np.std([d.centre[0] for d in dancers]) > 2.0


def test_rendered_figure_covers_its_joints_and_background_stays_still():
    dancer = _dancer(1)
    joints = sd.dance(BEATS[:4], np.ones(4), _loud, "WA", dancer, 90)
    frames = list(sd.render(joints, dancer, 128, 96))
    assert len(frames) == 90 and frames[0].shape == (96, 128, 3) and frames[0].dtype == np.uint8
    canvas = sd.background(np.random.default_rng(dancer.seed + 1), 128, 96)
    idx = {n: i for i, n in enumerate(sd.JOINTS)}
    mid_torso = ((joints[45, idx["neck"]] + joints[45, idx["pelvis"]]) / 2).round().astype(int)
    x, y = mid_torso
    np.testing.assert_array_equal(frames[45][y, x], dancer.shirt)
    # Far from every joint, the frame is the background.
    far = np.ones((96, 128), bool)
    for p in joints[45]:
        cv2.circle(far.view(np.uint8), tuple(p.round().astype(int)), int(dancer.torso), 0, -1)
    assert far.sum() > 1000
    np.testing.assert_array_equal(frames[45][far], canvas[far])


def test_video_roundtrip(tmp_path):
    dancer = _dancer(2)
    joints = sd.dance(BEATS[:4], np.ones(4), _loud, "JS", dancer, 60)
    frames = list(sd.render(joints, dancer, 96, 64))
    assert sd.write_video(tmp_path / "v.mp4", iter(frames), 96, 64) == 60
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    assert cap.get(cv2.CAP_PROP_FPS) == 60
    back = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        back.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    assert len(back) == 60 and back[0].shape == (64, 96, 3)
    mse = np.mean([(a.astype(float) - b) ** 2 for a, b in zip(frames, back)])
    assert 10 * np.log10(255**2 / mse) > 28


def test_unknown_genre():
    with pytest.raises(ValueError, match="unknown genre"):
        sd.key_poses(BEATS, np.ones(len(BEATS)), _loud, "XX", _dancer())


@pytest.mark.parametrize("lead_in_s", [0.1, 0.3])
def test_phrases_start_on_the_downbeat(monkeypatch, lead_in_s):
    # A vocabulary of one two-key move (sway right, sway left): the key on each beat follows the
    # beat's place in the bar (beat 0 a downbeat), also when the dance skips a too-early beat 0.
    monkeypatch.setitem(sd.GENRE_MOVES, "BR", ("sway",))
    beats = lead_in_s + np.arange(16) * 0.5
    times, poses = sd.key_poses(beats, np.full(16, 0.8), _loud, "BR", _dancer(off_beat_rate=0.0, amplitude=1.0))
    keyed = np.searchsorted(beats, sd.MIN_FIRST_KEY_S)
    assert keyed == (1 if lead_in_s < sd.MIN_FIRST_KEY_S else 0) and len(times) == 1 + 16 - keyed
    root_x = poses[1:, sd.POSE.index("root_x")]
    np.testing.assert_array_equal(np.sign(root_x), [1 if b % 2 == 0 else -1 for b in range(keyed, 16)])
