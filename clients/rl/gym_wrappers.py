"""The dance reward as a gymnasium wrapper, for CleanRL, TorchRL, RLlib or a loop of your own.

`DanceRewardVecEnv` does the same for a stable-baselines3 VecEnv, with one batched request for all
envs; `DanceReward` wraps one gymnasium env and asks the scorer once per step, so several of them
run under ``gymnasium.vector.SyncVectorEnv`` (or any vector env) as they are. Importing
``clients.rl.envs`` (which this module does) registers ``flowdance/CartPole-v0`` and
``flowdance/UR5e-v0`` with gymnasium.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from clients.rl.envs import DEFAULT_FRAME_SIZE, MAX_EPISODE_STEPS, make_dance_env
from clients.rl.music_library import MusicLibrary
from clients.rl.reward_wrapper import dance_reward, dancer_observation, dancer_observation_space
from flowdance_client import RewardScorer


class DanceReward(gym.Wrapper):
    """One dancer: observations ``[h^m_t ; s_t]`` (``embedding_dim + state_dim`` float32), the reward
    ``reward_scale * (s + 1) / 2 + penalty`` from the similarity ``s`` of the step's frame pair
    to the music, and ``info["dance"] = {"similarity", "penalty", "reward_scale"}``.

    ``env``: made by `clients.rl.envs.make_dance_env` with ``library``'s tracks (so its info
    carries ``frame``, ``track_id`` and ``music_frame``); ``scorer``: a `RewardClient` or a
    `LocalRewardModel`.
    """

    def __init__(self, env: gym.Env, scorer: RewardScorer, library: MusicLibrary):
        super().__init__(env)
        self.observation_space = dancer_observation_space(env.observation_space, library.embedding_dim)
        self.scorer, self.library = scorer, library
        self._previous: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        state, info = self.env.reset(**kwargs)
        self._previous = info["frame"]
        return self._observe(state, info), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._previous is None:
            raise RuntimeError("call reset() before step()")
        state, _, terminated, truncated, info = self.env.step(action)
        pair = np.stack([self._previous, info["frame"]])[None]
        similarity = float(self.scorer.reward(frames=pair, track_ids=[info["track_id"]], track_frames=[info["music_frame"]]).similarity[0])
        reward = float(dance_reward(np.array([similarity]), np.array([info["reward_scale"]]), np.array([info["penalty"]]))[0])
        info = dict(info, dance={"similarity": similarity, "penalty": float(info["penalty"]), "reward_scale": float(info["reward_scale"])})
        self._previous = info["frame"]
        return self._observe(state, info), reward, terminated, truncated, info

    def _observe(self, state: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        music = self.library.music_observation([info["track_id"]], [info["music_frame"]])
        return dancer_observation(music, np.asarray(state)[None])[0]


def make_dancer(
    env_id: str,
    scorer: RewardScorer,
    music: Sequence[str | Path] | MusicLibrary,
    *,
    frame_size: int = DEFAULT_FRAME_SIZE,
    max_steps: int = MAX_EPISODE_STEPS,
    env_options: Mapping[str, Any] | None = None,
) -> DanceReward:
    """``env_id`` (``cartpole``, ``ur5`` or any gymnasium id that renders rgb_array) dancing to
    ``music`` (audio files, registered with ``scorer``, or a `MusicLibrary` already registered)."""
    library = music if isinstance(music, MusicLibrary) else MusicLibrary.register(scorer, music, progress=False)
    env = make_dance_env(env_id, tracks=library.episodes(), frame_size=frame_size, max_steps=max_steps, env_options=env_options)
    return DanceReward(env, scorer, library)
