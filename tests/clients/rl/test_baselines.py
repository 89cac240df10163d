import gymnasium as gym
import numpy as np
import pytest

from clients.rl.baselines import BPMPolicy, RandomPolicy
from dance.data.synth_music import synth_track
from dance.music import FPS, music_features

UR5_ACTIONS = gym.spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)


@pytest.fixture(scope="module")
def track(tmp_path_factory):
    """A generated 5 s track at 120 BPM: its truth and the beats dance.music finds in it."""
    path = tmp_path_factory.mktemp("bpm") / "mHO2.wav"
    truth = synth_track(path, 120.0, "HO", 5.0, seed=1)
    return truth, music_features(path, cache_dir=path.parent / "cache")


def commands(policy, frames, n_envs=1):
    obs = np.zeros((n_envs, 10), dtype=np.float32)
    return np.stack([policy.predict(obs)[0] for _ in range(frames)])


def change_frames(actions):
    """Frames whose command differs from the frame before (frame 0 has no frame before)."""
    changed = np.any(actions[1:] != actions[:-1], axis=tuple(range(1, actions.ndim)))
    return np.flatnonzero(changed) + 1


def test_bpm_command_changes_exactly_on_the_tracks_beats(track):
    truth, music = track
    frames = len(music.features)
    beats = music.beats
    # The beats it follows are the track's: within 2 frames of the synthesised beat times.
    true_frames = np.floor(np.asarray(truth.beat_times) * FPS)
    assert len(beats) >= 8
    assert all(np.abs(true_frames - b).min() <= 2 for b in beats)

    actions = commands(BPMPolicy(UR5_ACTIONS, beats, seed=0), frames)
    assert actions.shape == (frames, 1, 7)
    np.testing.assert_array_equal(change_frames(actions), beats[(beats > 0) & (beats < frames)])
    assert np.all(actions >= -1) and np.all(actions <= 1)
    # A quarter note at 120 BPM is 30 frames: the command holds for that long between beats.
    assert np.median(np.diff(change_frames(actions))) == pytest.approx(30, abs=1)


def test_bpm_commands_are_shared_by_a_batch_and_replayed_on_episode_start(track):
    _, music = track
    policy = BPMPolicy(UR5_ACTIONS, music.beats, seed=7)
    first = commands(policy, 100, n_envs=3)
    assert np.all(first[:, 0] == first[:, 2])  # one song clock, one command for every env
    replay, _ = policy.predict(np.zeros((3, 10)), episode_start=np.array([True, True, True]))
    np.testing.assert_array_equal(replay, first[0])
    other_seed = commands(BPMPolicy(UR5_ACTIONS, music.beats, seed=8), 100, n_envs=3)
    assert not np.array_equal(other_seed, first)


def test_bpm_with_discrete_actions_only_switches_on_beats():
    beats = np.array([20, 50, 80])
    actions = commands(BPMPolicy(gym.spaces.Discrete(2), beats, seed=0), 100)
    assert set(np.unique(actions)) <= {0, 1}
    assert set(change_frames(actions)) <= set(beats)


def test_random_policy_redraws_every_step_within_bounds_and_is_seeded():
    actions = commands(RandomPolicy(UR5_ACTIONS, seed=1), 50, n_envs=2)
    assert actions.shape == (50, 2, 7)
    assert len(change_frames(actions)) == 49
    assert not np.array_equal(actions[:, 0], actions[:, 1])
    assert np.all(np.abs(actions) <= 1)
    np.testing.assert_array_equal(actions, commands(RandomPolicy(UR5_ACTIONS, seed=1), 50, n_envs=2))
    # Uniform on [-1, 1]: mean 0, variance 1/3 (700 draws per dimension: loose bounds).
    assert abs(actions.mean()) < 0.1 and actions.var() == pytest.approx(1 / 3, abs=0.05)


def test_unbounded_actions_are_refused():
    unbounded = gym.spaces.Box(-np.inf, np.inf, shape=(2,))
    with pytest.raises(ValueError, match="bounded"):
        BPMPolicy(unbounded, np.array([10]))
    with pytest.raises(ValueError, match="bounded"):
        RandomPolicy(unbounded)
