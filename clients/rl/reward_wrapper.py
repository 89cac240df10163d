"""The dance reward for a whole VecEnv, from one batched reward-service request per step.

Workers only simulate and render; the reward client and the music library live here, in the main
process (docs/internals.md, pitfalls: no model in forked workers). Each env reports its frame, its ``(track_id,
music_frame)`` and its ``penalty`` / ``reward_scale`` in ``info``; this wrapper

- sends the current frames of all envs with their track references in **one** ``/streams``
  request (the service keeps each env's previous frame; `flowdance_client.FrameStreams`), or the
  frame pairs (previous, current) in one ``/reward`` request (``streams=False``), or their flows,
  computed by the flow service (with a flow client) or by the in-process model's DIS, in one
  reward request: with ``overlap`` the flow of a step is then computed beside the encoders of the
  step before,
- turns the cosine similarity ``s`` into the reward ``reward_scale * (s + 1) / 2 + penalty``,
- and builds the observations ``[h^m_t ; s_t]``.

Why ``(s + 1) / 2``: a step in the episode is then never worth less than no step, so ending an
episode early (CartPole leaving the view) can only lose reward, and the centre scale can only
lower it; with raw similarities, scaling a negative ``s`` towards 0 would pay for leaving the
centre and ending the episode would pay whenever the similarities are negative.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from clients.rl.deferred_rewards import DeferredRewards
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import MusicLibrary
from flowdance_client import FlowClient, FrameStreams, RewardClient, RewardScorer, RewardSocket


def dance_reward(similarity: np.ndarray, reward_scale: np.ndarray, penalty: np.ndarray) -> np.ndarray:
    """``reward_scale * (similarity + 1) / 2 + penalty``, all ``(N,)``; float32 ``(N,)``."""
    return (np.asarray(reward_scale) * (np.asarray(similarity) + 1.0) / 2.0 + np.asarray(penalty)).astype(np.float32)


def dancer_observation(music: np.ndarray, states: np.ndarray) -> np.ndarray:
    """The policy's input ``[h^m_t ; s_t]``: music ``(N, D)`` and states ``(N, S)`` → ``(N, D + S)`` float32."""
    states = np.asarray(states, dtype=np.float32).reshape(len(music), -1)
    return np.concatenate([np.asarray(music, dtype=np.float32), states], axis=1)


def dancer_observation_space(state_space: gym.Space, music_dim: int) -> gym.spaces.Box:
    """The space of `dancer_observation`: ``music_dim`` unbounded music columns before the agent's
    flat Box state; ValueError for any other state space."""
    if not isinstance(state_space, gym.spaces.Box) or len(state_space.shape) != 1:
        raise ValueError(f"dancers need a flat Box observation (the agent state s_t), got {state_space}")
    low = np.concatenate([np.full(music_dim, -np.inf), state_space.low]).astype(np.float32)
    high = np.concatenate([np.full(music_dim, np.inf), state_space.high]).astype(np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32)


class DancerVecEnv(VecEnvWrapper):
    """What every dance reward wrapper shares: observations ``[music_t ; s_t]`` with ``music_dim``
    music columns before the agent state, and the previous frame of each env, so each step yields
    the frame pairs (previous, current) that the agent's flow is measured on."""

    def __init__(self, venv: VecEnv, music_dim: int):
        super().__init__(venv, observation_space=dancer_observation_space(venv.observation_space, music_dim))
        self._previous_frames: np.ndarray | None = None

    def _remember_frames(self, infos: list[dict[str, Any]]) -> None:
        """Frames of the infos the next step starts from (after a reset: the new episode's)."""
        self._previous_frames = np.stack([info["frame"] for info in infos])

    def _step_frame_pairs(self) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]], np.ndarray, np.ndarray]:
        """The wrapped step: ``(states, dones, infos, previous_frames, frames)``, frames uint8 ``(N, H, W, 3)``."""
        if self._previous_frames is None:
            raise RuntimeError("call reset() before step()")
        states, _, dones, infos = self.venv.step_wait()
        return states, dones, infos, self._previous_frames, np.stack([info["frame"] for info in infos])


class DanceRewardVecEnv(DancerVecEnv):
    """Replaces the envs' rewards with the dance reward and prepends h^m to their observations.

    ``venv``: envs made by `clients.rl.envs.make_dance_env` with the library's tracks, whose
    observation space is a 1-D Box. Observations become ``(n_envs, embedding_dim + state_dim)``
    float32. Each step's info gains ``dance``: ``{"similarity", "penalty", "reward_scale"}``.
    """

    def __init__(self, venv: VecEnv, client: RewardScorer, library: MusicLibrary, flow_client: FlowClient | None = None, streams: bool = True,
                 overlap: bool = False, transport: str = "auto"):
        """``streams``: with a `RewardClient` (and no flow client), send each frame once as frame
        streams instead of frame pairs (half the bytes per step). ``transport``: how each step
        reaches a `RewardClient`'s service: ``websocket`` (a message on one connection: /streams/ws
        for frame streams, /reward/ws for frame pairs and flows), ``http`` (a request each), or
        ``auto``, the WebSocket where the service has one (`flowdance_client.FrameStreams`,
        `flowdance_client.RewardSocket`).
        ``overlap``: score each step on worker threads while the next one is made, and answer it
        with zero rewards (`clients.rl.deferred_rewards`: for PPO with `use_deferred_rewards`,
        and instead of `VecMonitor`, whose episode returns would be the zeros)."""
        super().__init__(venv, library.embedding_dim)
        self.client = client
        self.flow_client = flow_client
        self.library = library
        self.streams = FrameStreams(client, venv.num_envs, transport=transport) if streams and isinstance(client, RewardClient) and flow_client is None else None
        # Each step's POST /reward, where frames are not streamed; one thread at a time calls it
        # (the main thread, or with overlap the one worker of its stage).
        self._scorer = RewardSocket(client, transport=transport) if isinstance(client, RewardClient) and self.streams is None else client
        self.deferred = DeferredRewards(venv.num_envs, dance_reward) if overlap else None
        # Where the frames' flow is computed apart from their reward, scoring takes two stages.
        self._flow = flow_client.flow if flow_client is not None else client.flow if isinstance(client, LocalRewardModel) else None

    def reset(self) -> np.ndarray:
        if self.deferred is not None:
            self.deferred.wait()  # the streams' last frames change below
        states = self.venv.reset()
        infos = list(self.venv.reset_infos)
        self._remember_frames(infos)
        if self.streams is not None:
            self.streams.start(range(self.num_envs), self._previous_frames)
        return self._observe(states, infos)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        states, dones, infos, previous, frames = self._step_frame_pairs()
        track_ids, music_frames = [info["track_id"] for info in infos], [info["music_frame"] for info in infos]
        scale = np.array([info["reward_scale"] for info in infos], dtype=np.float64)
        penalty = np.array([info["penalty"] for info in infos], dtype=np.float64)

        next_infos = list(infos)
        for i, done in enumerate(dones):
            if done:
                # The VecEnv already reset env i: its next frame and music position are the new episode's.
                next_infos[i] = self.venv.reset_infos[i]
                if "terminal_observation" in infos[i]:
                    terminal_state = infos[i]["terminal_observation"][None]
                    infos[i]["terminal_observation"] = self._observe(terminal_state, [infos[i]])[0]
        self._remember_frames(next_infos)
        restarted = np.flatnonzero(dones)
        stages = self._scoring(previous, frames, track_ids, music_frames, restarted, self._previous_frames[restarted])
        if self.deferred is not None:
            rewards = self.deferred.submit(stages, scale, penalty, dones, infos)
        else:
            similarity = stages[0]()
            for stage in stages[1:]:
                similarity = stage(similarity)
            rewards = dance_reward(similarity, scale, penalty)
            for i, info in enumerate(infos):
                info["dance"] = {"similarity": float(similarity[i]), "penalty": float(penalty[i]), "reward_scale": float(scale[i])}
        return self._observe(states, next_infos), rewards, dones, infos

    def _scoring(self, previous: np.ndarray, frames: np.ndarray, track_ids: list[str], music_frames: list[int], restarted: np.ndarray,
                 restart_frames: np.ndarray) -> tuple[Callable[..., np.ndarray], ...]:
        """A step's scoring as stages, the first called with nothing, each next one with what the
        one before returned, the last returning the similarities ``(N,)`` of the frame pairs
        (previous, current): the flow, then the reward of the flows, where the flow is computed
        apart (a flow client, or DIS in this process), so that with ``overlap`` the flow of one step
        runs beside the encoders of the step before; else one stage, the request."""
        if self.streams is not None:
            return (functools.partial(self._streamed_similarity, frames, track_ids, music_frames, restarted, restart_frames),)
        if self._flow is None:
            return (functools.partial(self._pairs_similarity, previous, frames, track_ids, music_frames),)
        return functools.partial(self._flow, previous, frames), functools.partial(self._flow_similarity, track_ids, music_frames)

    def _streamed_similarity(self, frames: np.ndarray, track_ids: list[str], music_frames: list[int], restarted: np.ndarray,
                             restart_frames: np.ndarray) -> np.ndarray:
        """The similarities ``(N,)`` of the streams' last frames and ``frames``, then the restarted
        envs' streams begun at their new episodes' first frames ``restart_frames``: in that order,
        as the service must see them."""
        similarity = np.asarray(self.streams.reward(frames, track_ids=track_ids, track_frames=music_frames).similarity, dtype=np.float64)
        if len(restarted):
            self.streams.start(restarted, restart_frames)
        return similarity

    def _pairs_similarity(self, previous: np.ndarray, frames: np.ndarray, track_ids: list[str], music_frames: list[int]) -> np.ndarray:
        """The similarities ``(N,)`` of the frame pairs (``previous``, ``frames``), both uint8 ``(N, H, W, 3)``: one request."""
        result = self._scorer.reward(frames=np.stack([previous, frames], axis=1), track_ids=track_ids, track_frames=music_frames)
        return np.asarray(result.similarity, dtype=np.float64)

    def _flow_similarity(self, track_ids: list[str], music_frames: list[int], flows: np.ndarray) -> np.ndarray:
        """The similarities ``(N,)`` of ``flows`` float32 ``(N, 2, H, W)``."""
        return np.asarray(self._scorer.reward(flows=flows, track_ids=track_ids, track_frames=music_frames).similarity, dtype=np.float64)

    def close(self) -> None:
        try:
            if self.deferred is not None:
                self.deferred.close()
            if self.streams is not None:
                self.streams.close()
            if isinstance(self._scorer, RewardSocket):
                self._scorer.close()
        finally:
            super().close()

    def _observe(self, states: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        music = self.library.music_observation([info["track_id"] for info in infos], [info["music_frame"] for info in infos])
        return dancer_observation(music, states)
