"""The scripted CartPole and UR5e arm dances of `clients.rl.probe` and its report, against a real exported model."""

import math

import numpy as np
import pytest

from clients.rl import probe
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import audio_files
from dance.metrics import kinematic_beats

BEATS = np.arange(10, 600, 30)  # 120 BPM at 60 FPS, first beat at frame 10
ARM_FRAMES = 300  # 5 s, ten of the beats: the arm is drawn frame by frame


def test_posed_dances_stop_on_their_keys_and_alternate_sides():
    x, theta = probe.posed_states(BEATS, 200, 0.0, -1)
    # Keys on frames 10, 40, 70, ...: left, right, left; half-way between two keys the cosine
    # ease is at the midpoint, the centre.
    assert x[10] == pytest.approx(-probe.KEY_X) and x[40] == pytest.approx(probe.KEY_X) and x[70] == pytest.approx(-probe.KEY_X)
    assert x[25] == pytest.approx(0.0, abs=1e-9) and theta[40] == pytest.approx(math.pi + probe.KEY_SWING)
    assert x[0] == 0.0 and theta[0] == math.pi  # starts at rest, hanging
    late, _ = probe.posed_states(BEATS, 200, 0.5, 1)
    assert late[25] == pytest.approx(probe.KEY_X) and late[55] == pytest.approx(-probe.KEY_X) and late[40] == pytest.approx(0.0, abs=1e-9)


def test_posed_dances_have_their_kinematic_beats_on_their_keys():
    dance = probe.dances(BEATS, "cartpole")
    _, on_speed, restarts = dance["posed, keys on the beats, first to the left"](600, 32)
    _, late_speed, _ = dance["posed, keys half a beat late, first to the right"](600, 32)
    assert restarts == 0
    # The speed falls to zero where the motion stops: on each beat, or half a beat later (the
    # first or last stop may sit too close to the ends to count as a local minimum).
    on, late = kinematic_beats(on_speed), kinematic_beats(late_speed)
    assert set(on) <= set(BEATS) and len(on) >= len(BEATS) - 2
    assert set(late) <= set(BEATS + 15) and len(late) >= len(BEATS) - 2


def test_pushed_dances_stay_in_view_and_holding_still_hardly_moves():
    dance = probe.dances(BEATS, "cartpole")
    video, speed, restarts = dance["pushed, holding still"](1200, 32)
    assert video.shape == (1200, 32, 32, 3) and len(speed) == 1200
    assert restarts == 0 and speed.max() < 0.5  # 20 s in view, hardly moving
    _, jitter, _ = dance["pushed, a random push every step"](600, 32)
    assert np.median(jitter) > np.median(speed)


def test_better_side_is_taken_per_song():
    scored = lambda *sims: [probe.Scored(v, 0.0, 0.0, 0) for v in sims]
    results = {"keys on, first to the left": scored(0.1, 0.5), "keys on, first to the right": scored(0.3, 0.2),
               "holding still": scored(0.9, 0.9)}
    assert probe.best_side_similarity(results) == {"keys on": pytest.approx(0.4)}


def test_similarity_is_the_models_mean_over_the_frame_pairs(model_dir, music_dir):
    with LocalRewardModel(model_dir) as model:
        song = audio_files(music_dir)[0]
        track = model.register_track(song)
        video, speed, restarts = probe.posed_dance(track.beats, 0.5, 1)(130, 32)
        scored = probe.score(model, track, video, speed, restarts)
        # All 129 pairs in one call (the probe scores them in chunks of REWARD_CHUNK).
        pairs = np.stack([video[:-1], video[1:]], axis=1)
        direct = model.reward(frames=pairs, track_ids=[track.track_id] * 129, track_frames=list(range(1, 130))).similarity
    assert scored.similarity == pytest.approx(float(direct.mean()), abs=1e-6)
    assert 0.0 <= scored.f1_16 <= 1.0 and 0.0 <= scored.align <= 1.0


def test_cli_prints_a_row_per_motion_and_reports_bad_input(model_dir, music_dir, tmp_path, capsys):
    out = tmp_path / "probe.md"
    args = ["--reward-model", str(model_dir), "--music", str(music_dir), "--store", str(tmp_path / "none"),
            "--songs", "1", "--seconds", "2", "--frame-size", "32", "--out", str(out)]
    assert probe.main(args) == 0
    text = out.read_text()
    assert text in capsys.readouterr().out
    assert text.startswith("Scripted CartPole dances") and "| left the view |" in text  # the default agent
    for name in probe.dances(BEATS, "cartpole"):
        assert f"| {name} |" in text
    assert "Similarity of the better side on each song" in text
    assert probe.main(["--reward-model", str(tmp_path), "--music", str(music_dir)]) == 1
    err = capsys.readouterr().err
    assert "cannot load the reward model" in err and "Traceback" not in err


@pytest.mark.robosuite
def test_posed_arm_dances_have_their_kinematic_beats_on_their_keys():
    dance = probe.dances(BEATS, "ur5")
    _, on_speed, _ = dance["posed, keys on the beats, first to the right"](ARM_FRAMES, 32)
    _, late_speed, _ = dance["posed, keys half a beat late, first to the left"](ARM_FRAMES, 32)
    beats = BEATS[BEATS < ARM_FRAMES]
    on, late = kinematic_beats(on_speed), kinematic_beats(late_speed)
    assert set(on) <= set(beats) and len(on) >= len(beats) - 2
    assert set(late) <= set(beats + 15) and len(late) >= len(beats) - 2


@pytest.mark.robosuite
def test_posed_arm_dances_stay_above_the_base_and_move_visibly():
    for name, perform in probe.dances(BEATS, "ur5").items():
        video, speed, below = perform(ARM_FRAMES, 32)
        assert video.shape == (ARM_FRAMES, 32, 32, 3) and speed.shape == (ARM_FRAMES,)
        assert below == 0, name  # env.lowest_link_height() >= 0 in every frame
        changed = np.abs(np.diff(video.astype(np.int16), axis=0)).max(axis=(1, 2, 3)) > 0
        if name == "posed, holding still":
            assert not changed.any() and not speed.any()
        else:
            assert changed.all(), name  # even at the keys, where the eased motion slows to a stop
    # From one key to the next the arm sweeps across the frame, not a pixel or two.
    video, _, _ = probe.dances(BEATS, "ur5")["posed, keys on the beats, first to the left"](50, 32)
    assert (np.abs(video[10].astype(np.int16) - video[40]).max(axis=2) > 40).sum() > 30
    # The count is real: the standing arm leant forward 1 rad at the shoulder takes the gripper below the base.
    assert probe.arm_dance(lambda frames: np.tile([0.0, 1.0, 0.0, 0.0, 0.0, 0.0], (frames, 1)))(3, 32)[2] == 3


@pytest.mark.robosuite
def test_arm_keys_to_the_right_sway_the_gripper_to_the_right_of_the_image():
    env = probe.posing_env(32)
    sim = env._stage.sim
    grip = sim.model.site_name2id("gripper0_right_grip_site")
    sideways = {}
    for side in (-1, 0, 1):
        env.draw_pose(env.rest_pose + side * probe.ARM_KEY)
        sideways[side] = sim.data.site_xpos[grip][1]  # the front camera looks along -x: image right is +y
    assert sideways[1] > sideways[0] + 0.1 and sideways[-1] < sideways[0] - 0.1


@pytest.mark.robosuite
def test_cli_probes_the_arm(model_dir, music_dir, tmp_path, capsys):
    assert "{cartpole,ur5}" in probe.build_parser().format_help()
    args = ["--agent", "ur5", "--reward-model", str(model_dir), "--music", str(music_dir), "--store", str(tmp_path / "none"),
            "--songs", "1", "--seconds", "2", "--frame-size", "32"]
    assert probe.main(args) == 0
    text = capsys.readouterr().out
    assert "Scripted UR5e arm dances" in text and "| frames below the base |" in text
    for name in probe.dances(BEATS, "ur5"):
        assert f"| {name} | " in text and text.split(f"| {name} | ")[1].split("\n")[0].endswith("| 0.0 |")
    assert "Similarity of the better side on each song" in text
