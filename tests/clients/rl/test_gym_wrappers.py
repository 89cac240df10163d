import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from clients.rl.gym_wrappers import DanceReward, make_dancer
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import audio_files
from dance.data.synth_music import synth_track

REPO = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def scorer(model_dir):
    with LocalRewardModel(model_dir) as model:
        yield model


def test_reward_and_observation_are_the_dance_reward_of_each_frame_pair(scorer, music_dir):
    env = make_dancer("cartpole", scorer, audio_files(music_dir), frame_size=32, max_steps=50)
    assert isinstance(env, DanceReward) and env.observation_space.shape == (512 + 5,)  # h^m and the 5-value CartPole state
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    obs, info = env.reset(seed=3)
    track = env.library.tracks[info["track_id"]]
    assert np.array_equal(obs[:512], track.embeddings[info["music_frame"]]) and obs.dtype == np.float32
    previous = info["frame"]
    for action in (0, 1, 1, 0):
        obs, reward, terminated, truncated, info = env.step(action)
        # Worked out here: the scorer asked directly about the same frame pair and music position.
        similarity = scorer.reward(frames=np.stack([previous, info["frame"]])[None], track_ids=[info["track_id"]],
                                   track_frames=[info["music_frame"]]).similarity[0]
        assert reward == pytest.approx(info["reward_scale"] * (similarity + 1) / 2 + info["penalty"], abs=1e-6)
        assert info["dance"]["similarity"] == pytest.approx(similarity, abs=1e-6)
        assert np.array_equal(obs[:512], track.embeddings[info["music_frame"]]) and np.isfinite(obs[512:]).all()
        previous = info["frame"]
    env.close()


def test_any_gymnasium_env_with_frames_dances_in_a_vector_env(scorer, music_dir):
    envs = gym.vector.SyncVectorEnv([lambda: make_dancer("Pendulum-v1", scorer, audio_files(music_dir), frame_size=32)] * 2)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, 512 + 3)
    for _ in range(3):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert reward.shape == (2,) and np.all((reward >= 0) & (reward <= 1))  # (s + 1) / 2 with no penalty
    envs.close()


def test_the_readme_loop_runs_verbatim(model_dir, tmp_path):
    readme = (REPO / "README.md").read_text()
    (block,) = [b for b in re.findall(r"```python\n(.*?)```", readme, flags=re.S) if "make_dancer" in b]
    song = re.search(r"demo-out/corpus/music/(m\w+)\.wav", block).group(1)
    (tmp_path / "demo-out/corpus/music").mkdir(parents=True)
    synth_track(tmp_path / f"demo-out/corpus/music/{song}.wav", bpm=100.0, genre=song[1:3], seconds=4.0, seed=0)
    (tmp_path / "demo-out/models").symlink_to(model_dir)
    ran = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert ran.returncode == 0, ran.stderr[-3000:]
    assert ran.stdout.startswith("(2, 517)")


def test_the_vector_wrapper_scores_every_env_in_one_request_and_skips_the_reset_step(scorer, music_dir):
    from clients.rl.envs import make_dance_env
    from clients.rl.gym_wrappers import DanceRewardVector
    from clients.rl.music_library import MusicLibrary

    library = MusicLibrary.register(scorer, audio_files(music_dir), progress=False)
    envs = gym.vector.SyncVectorEnv([lambda: make_dance_env("cartpole", tracks=library.episodes(), frame_size=32, max_steps=3)] * 2)
    vector = DanceRewardVector(envs, scorer, library)
    assert vector.single_observation_space.shape == (512 + 5,) and vector.observation_space.shape == (2, 512 + 5)
    calls = []
    original = scorer.reward
    scorer.reward = lambda **kw: calls.append(len(kw["frames"])) or original(**kw)
    try:
        obs, infos = vector.reset(seed=0)
        previous = np.array(infos["frame"])
        for step in range(5):
            obs, rewards, terminated, truncated, infos = vector.step(np.array([0, 1]))
            frames = np.asarray(infos["frame"])
            if step == 3:  # episodes of 3 steps: this step resets both envs (gymnasium's next-step autoreset)
                assert np.isnan(infos["dance"]["similarity"]).all() and (rewards == 0).all()
                assert not (terminated | truncated).any()
            else:
                expected = original(frames=np.stack([previous, frames], 1), track_ids=list(infos["track_id"]), track_frames=infos["music_frame"]).similarity
                np.testing.assert_allclose(infos["dance"]["similarity"], expected, atol=1e-6)
                np.testing.assert_allclose(rewards, infos["reward_scale"] * (expected + 1) / 2 + infos["penalty"], atol=1e-6)
            for i in range(2):
                track = library.tracks[infos["track_id"][i]]
                np.testing.assert_array_equal(obs[i, :512], track.embeddings[infos["music_frame"][i]])
            previous = frames
    finally:
        scorer.reward = original
    assert calls == [2, 2, 2, 2]  # one request of both envs per scored step, none for the reset step
    with pytest.raises(ValueError, match="NEXT_STEP"):
        DanceRewardVector(gym.vector.SyncVectorEnv([lambda: make_dance_env("cartpole", tracks=library.episodes())], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP), scorer, library)
