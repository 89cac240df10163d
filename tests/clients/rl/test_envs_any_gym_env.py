import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import clients.rl.envs as envs
from clients.rl.envs.frames import FramesInInfo


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "Acrobot-v1"])
def test_classic_control_envs_dance_with_frames_and_the_music_clock(env_id):
    env = envs.make_dance_env(env_id, tracks=[("t", 500)], frame_size=32, max_steps=300)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    start = info["music_frame"]
    assert info["frame"].shape == (32, 32, 3) and info["frame"].dtype == np.uint8
    assert (info["penalty"], info["reward_scale"]) == (0.0, 1.0)
    assert "speed" not in info  # no joint velocities here: dance.py falls back to flow magnitude
    frames = [info["frame"]]
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        frames.append(info["frame"])
    assert reward == 0.0  # the env's own task reward is not the dance reward
    assert info["music_frame"] == start + 5
    assert any(np.abs(a.astype(int) - b).sum() > 0 for a, b in zip(frames, frames[1:]))


def test_native_time_limit_gives_way_to_the_dance_episode_length():
    env = envs.make_dance_env("Pendulum-v1", max_steps=250)  # Pendulum's own limit is 200
    env.reset(seed=0)
    for step in range(1, 251):
        *_, truncated, _ = env.step(env.action_space.sample())
        if truncated:
            break
    assert step == 250


def test_mujoco_env_reports_joint_speed():
    env = envs.make_dance_env("InvertedPendulum-v5", frame_size=32)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))
    qvel = env.unwrapped.data.qvel
    assert info["speed"] == pytest.approx(float(np.sqrt((qvel**2).sum())))
    assert info["speed"] > 0


def test_env_without_rgb_frames_is_refused():
    with pytest.raises(ValueError, match="rgb_array"):
        FramesInInfo(gym.make("Pendulum-v1"))
