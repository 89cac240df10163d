"""The scripted CartPole motions of `clients.rl.probe` and its report, against a real exported model."""

import numpy as np
import pytest

from clients.rl import probe
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import audio_files

BEATS = np.arange(10, 600, 30)  # 120 BPM at 60 FPS, first beat at frame 10


def test_pushes_are_centred_where_asked_and_alternate():
    still = np.zeros(5)  # at rest at the centre: hold_still pushes left (0)
    between = probe.push_controller(BEATS, 0.5)
    actions = [between(t, still, None) for t in range(0, 100)]
    # Half-way between beats 10 and 40 is frame 25: frames 21-24 one way, 25-28 back.
    first, second = actions[21:25], actions[25:29]
    assert len(set(first)) == 1 and len(set(second)) == 1 and first[0] != second[0]
    # The next push (around frame 55) goes the other way round.
    assert actions[51:55] == second and actions[55:59] == first
    assert all(a == probe.hold_still(still) for t, a in enumerate(actions) if not (21 <= t < 29 or 51 <= t < 59 or 81 <= t < 89))
    on = probe.push_controller(BEATS, 0.0)
    assert [on(t, still, None) for t in range(6, 14)] in ([1] * 4 + [0] * 4, [0] * 4 + [1] * 4)


def test_scripted_dances_stay_in_view_and_holding_still_hardly_moves():
    controller = probe.push_controller(BEATS, 0.5)
    video, speed, restarts = probe.perform(controller, 600, 32)
    assert video.shape == (600, 32, 32, 3) and len(speed) == 600 and restarts == 0
    _, still, restarts = probe.perform(lambda t, s, rng: probe.hold_still(s), 1200, 32)
    assert restarts == 0 and still.max() < 0.5  # 20 s in view, hardly moving


def test_similarity_is_the_models_mean_over_the_frame_pairs(model_dir, music_dir):
    with LocalRewardModel(model_dir) as model:
        song = audio_files(music_dir)[0]
        track = model.register_track(song)
        video, speed, restarts = probe.perform(probe.push_controller(track.beats, 0.5), 130, 32)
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
    for name in probe.motions(BEATS):
        assert f"| {name} |" in text
    assert probe.main(["--reward-model", str(tmp_path), "--music", str(music_dir)]) == 2
    err = capsys.readouterr().err
    assert "cannot load the reward model" in err and "Traceback" not in err
