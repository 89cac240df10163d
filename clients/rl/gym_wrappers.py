"""The dance reward as a gymnasium wrapper, for CleanRL, TorchRL, RLlib or a loop of your own.

`DanceRewardVecEnv` does the same for a stable-baselines3 VecEnv, with one batched request for all
envs; `DanceReward` wraps one gymnasium env and asks the scorer once per step, so several of them
run under ``gymnasium.vector.SyncVectorEnv`` (or any vector env) as they are; `DanceRewardVector`
wraps a whole gymnasium vector env with one batched request per step. Importing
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


class DanceRewardVector(gym.vector.VectorWrapper):
    """`DanceReward` for a whole gymnasium vector env, with one batched request per step (CleanRL's
    and TorchRL's ``SyncVectorEnv`` / ``AsyncVectorEnv`` loops): observations ``(num_envs,
    embedding_dim + state_dim)``, rewards ``(num_envs,)``, ``infos["dance"]`` with ``similarity``,
    ``penalty`` and ``reward_scale`` arrays.

    ``env``: a vector env of `clients.rl.envs.make_dance_env` dancers with ``library``'s tracks, in
    gymnasium's default autoreset mode (next step): the step that resets a finished env earns it
    no reward and no score (``similarity`` NaN there), as in gymnasium's own convention, and that
    env's next pair starts from its new episode's first frame.
    """

    def __init__(self, env: gym.vector.VectorEnv, scorer: RewardScorer, library: MusicLibrary):
        super().__init__(env)
        mode = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        if mode != gym.vector.AutoresetMode.NEXT_STEP:
            raise ValueError(f"DanceRewardVector needs autoreset_mode NEXT_STEP (gymnasium's default), got {mode}")
        self.single_observation_space = dancer_observation_space(env.single_observation_space, library.embedding_dim)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, env.num_envs)
        self.scorer, self.library = scorer, library
        self._previous: np.ndarray | None = None
        self._resetting = np.zeros(env.num_envs, dtype=bool)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        states, infos = self.env.reset(**kwargs)
        self._previous = np.array(infos["frame"])
        self._resetting[:] = False
        return self._observe(states, infos), infos

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._previous is None:
            raise RuntimeError("call reset() before step()")
        states, _, terminated, truncated, infos = self.env.step(actions)
        frames = np.asarray(infos["frame"])
        scored = np.flatnonzero(~self._resetting)
        similarity = np.full(self.num_envs, np.nan)
        if len(scored):
            pairs = np.stack([self._previous[scored], frames[scored]], axis=1)
            track_ids = [str(t) for t in np.asarray(infos["track_id"])[scored]]
            answer = self.scorer.reward(frames=pairs, track_ids=track_ids, track_frames=np.asarray(infos["music_frame"])[scored])
            similarity[scored] = answer.similarity
        scale, penalty = np.asarray(infos["reward_scale"], dtype=np.float64), np.asarray(infos["penalty"], dtype=np.float64)
        rewards = np.where(self._resetting, 0.0, dance_reward(np.nan_to_num(similarity), scale, penalty)).astype(np.float32)
        infos = dict(infos, dance={"similarity": similarity, "penalty": penalty, "reward_scale": scale})
        self._previous = frames.copy()
        self._resetting = np.logical_or(terminated, truncated)
        return self._observe(states, infos), rewards, terminated, truncated, infos

    def _observe(self, states: np.ndarray, infos: Mapping[str, Any]) -> np.ndarray:
        music = self.library.music_observation([str(t) for t in infos["track_id"]], [int(f) for f in infos["music_frame"]])
        return dancer_observation(music, states)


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
