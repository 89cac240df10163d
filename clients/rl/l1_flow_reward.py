"""The "Proposed w/o RM" baseline (paper §4.3.1): reward from the L1 distance to a human dancer's flow.

No reward model: the policy sees the raw 35-d music feature ``m_t`` with its state ``s_t``, and
its reward is ``r_t = -|O^a_t - O^h_t|_1``, where ``O^a_t`` is the agent's optical flow from
frame ``t-1`` to ``t`` (computed by the flow service) and ``O^h_t`` the stored flow of a human
video danced to the same music, at the same music frame. Because the human flow exists only
while the human video lasts, an episode ends (truncated) at the video's last frame.

The L1 norm is taken per pixel over the two flow components and averaged over the pixels:
``mean_{y,x} (|a_x - h_x| + |a_y - h_y|)``, in pixels per frame at the agent's frame size (the
human flow is resized to that size, its vectors rescaled with it). Averaging rather than summing
keeps the reward's scale independent of the frame size.

The env's penalties (CartPole leaving the view, UR5e below its base) are added as they are; the
CartPole centre scale is not applied, since scaling a negative reward towards 0 would pay the
cart for leaving the centre.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from clients.rl.baselines import MusicClock, song_starts
from clients.rl.music_library import MusicLibrary
from clients.rl.reward_wrapper import DancerVecEnv, dancer_observation
from dance.data.store import Store
from dance.music import N_FEATURES
from dance.reward.preprocess import prepare_flow
from flowdance_client import FlowClient


def l1_flow_distance(agent: np.ndarray, human: np.ndarray) -> np.ndarray:
    """Per-pixel L1 of the flow difference, averaged over pixels: ``(N, 2, H, W)`` twice → ``(N,)`` float64.

    ``mean over (y, x) of |agent_x - human_x| + |agent_y - human_y|`` in pixels per frame.
    """
    agent, human = np.asarray(agent, dtype=np.float64), np.asarray(human, dtype=np.float64)
    if agent.shape != human.shape or agent.ndim != 4 or agent.shape[1] != 2:
        raise ValueError(f"flows must both be (N, 2, H, W) of the same shape, got {agent.shape} and {human.shape}")
    return np.abs(agent - human).sum(axis=1).mean(axis=(1, 2))


def l1_flow_reward(distance: np.ndarray, penalty: np.ndarray) -> np.ndarray:
    """``-distance + penalty``, both ``(N,)``: float32 ``(N,)``."""
    return (-np.asarray(distance, dtype=np.float64) + np.asarray(penalty, dtype=np.float64)).astype(np.float32)


class L1FlowRewardVecEnv(DancerVecEnv):
    """Rewards ``-|O^a_t - O^h_t|_1`` (+ the env penalty) from one batched flow request per step.

    ``venv``: envs made by `clients.rl.envs.make_dance_env` with ``library``'s tracks (square frames,
    a flat Box state). Each track is matched, by its file stem (the music id), with the ``store``'s
    human videos of that music; each episode dances with one of them drawn at random, and starts
    again inside that video when the env drew a start after it. Observations are
    ``(n_envs, 35 + state_dim)`` float32: the store's music feature row at the env's music frame, then
    the state. Each step's info gains ``l1_flow``: ``{"distance", "penalty", "video_id"}``.
    """

    def __init__(self, venv: VecEnv, flow_client: FlowClient, store: Store, library: MusicLibrary, seed: int = 0):
        super().__init__(venv, N_FEATURES)
        self.flow_client = flow_client
        self.store = store
        self._rng = np.random.default_rng(seed)
        self._max_steps = list(venv.get_attr("max_steps"))
        self._music = {}  # track_id -> (T, 35) raw music features from the store
        self._videos = {}  # track_id -> [(video_id, usable frames)]
        missing = []
        for track_id, track in library.tracks.items():
            music_id = track.path.stem
            videos = [v for v in store.videos() if v["music_id"] == music_id]
            if not videos:
                missing.append(music_id)
                continue
            features = store.music(music_id).features
            self._music[track_id] = features
            # (video_id, last music frame with a human flow): the video, its music and the track all last that long.
            self._videos[track_id] = [(v["video_id"], min(int(v["frames"]), len(features), track.frames) - 1) for v in videos]
            self._videos[track_id] = [(video_id, last) for video_id, last in self._videos[track_id] if last >= 1]
            if not self._videos[track_id]:
                missing.append(music_id)
        if missing:
            raise ValueError(f"store {store.path} has no human video (of 2 frames or more) for the music {', '.join(sorted(missing))}: "
                             "the w/o RM reward needs one for every song the agent dances to")
        self._episode_video: list[tuple[str, int]] = [("", 0)] * self.num_envs

    def reset(self) -> np.ndarray:
        states = self.venv.reset()
        infos = list(self.venv.reset_infos)
        for i in range(self.num_envs):
            states[i], infos[i] = self._begin_episode(i, states[i], infos[i])
        self._remember_frames(infos)
        return self._observe(states, infos)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        states, dones, infos, previous, frames = self._step_frame_pairs()
        agent_flow = self.flow_client.flow(previous, frames)
        human_flow = np.stack([self._human_flow(i, info["music_frame"], frames.shape[1:3]) for i, info in enumerate(infos)])
        distance = l1_flow_distance(agent_flow, human_flow)
        penalty = np.array([info["penalty"] for info in infos], dtype=np.float64)
        rewards = l1_flow_reward(distance, penalty)

        dones = dones.copy()
        next_infos = list(infos)
        for i, info in enumerate(infos):
            video_id, last_frame = self._episode_video[i]
            info["l1_flow"] = {"distance": float(distance[i]), "penalty": float(penalty[i]), "video_id": video_id}
            if not dones[i] and info["music_frame"] >= last_frame:
                # The human video is over: no O^h for the next step, so the episode ends here.
                dones[i] = True
                info["TimeLimit.truncated"] = True
                info["terminal_observation"] = states[i].copy()
                states[i], next_infos[i] = self._restart(i, info["track_id"])
            elif dones[i]:
                states[i], next_infos[i] = self._begin_episode(i, states[i], self.venv.reset_infos[i])
            if dones[i] and "terminal_observation" in info:
                info["terminal_observation"] = self._observe(info["terminal_observation"][None], [info])[0]
        self._remember_frames(next_infos)
        return self._observe(states, next_infos), rewards, dones, infos

    def _begin_episode(self, i: int, state: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw env ``i``'s human video; restart the env inside it when its start frame is past its end."""
        track_id = info["track_id"]
        videos = self._videos[track_id]
        self._episode_video[i] = videos[int(self._rng.integers(len(videos)))]
        if info["music_frame"] >= self._episode_video[i][1]:
            return self._restart(i, track_id, keep_video=True)
        return state, info

    def _restart(self, i: int, track_id: str, keep_video: bool = False) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset env ``i`` to ``track_id`` at a start inside its (new, unless ``keep_video``) human video."""
        if not keep_video:
            videos = self._videos[track_id]
            self._episode_video[i] = videos[int(self._rng.integers(len(videos)))]
        # As MusicEpisodes draws starts: early enough that max_steps fit before the end.
        latest = max(0, self._episode_video[i][1] - self._max_steps[i])
        start = int(self._rng.integers(latest + 1))
        state, info = self.venv.env_method("reset", indices=[i], options={"track_id": track_id, "start": start})[0]
        return np.asarray(state), info

    def _human_flow(self, i: int, music_frame: int, size: tuple[int, int]) -> np.ndarray:
        height, width = size
        if height != width:
            raise ValueError(f"the w/o RM reward needs square agent frames, got {height}x{width}")
        video_id, _ = self._episode_video[i]
        return prepare_flow(np.array(self.store.flows(video_id)[music_frame : music_frame + 1]), height)[0]

    def _observe(self, states: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        music = np.stack([self._music[info["track_id"]][info["music_frame"]] for info in infos])
        return dancer_observation(music, states)


def make_l1_flow_wrapper(venv: VecEnv, flow_client: FlowClient, store: str | Path | Store, library: MusicLibrary, seed: int = 0) -> L1FlowRewardVecEnv:
    """The w/o RM training env: ``venv`` (made with ``library``'s tracks) rewarded against ``store``'s human flows."""
    return L1FlowRewardVecEnv(venv, flow_client, store if isinstance(store, Store) else Store(store), library, seed=seed)


class RawMusicPolicy:
    """Lets a w/o RM policy (trained on ``[m_t ; s_t]``) dance where observations are ``[h^m_t ; s_t]``.

    `clients.rl.rollouts.perform` builds reward-model observations; this adapter keeps the music clock
    (one `predict` per music frame from frame 0, see `clients.rl.baselines`), drops the leading
    ``h^m`` columns and puts the raw feature row ``features[frame]`` ``(35,)`` in their place.
    """

    def __init__(self, policy: Any, features: np.ndarray):
        self.policy = policy
        self.features = np.asarray(features, dtype=np.float32)
        self.state_dim = int(policy.observation_space.shape[0]) - N_FEATURES
        if self.state_dim < 0 or self.features.ndim != 2 or self.features.shape[1] != N_FEATURES:
            raise ValueError(f"a w/o RM policy takes {N_FEATURES} music features + the state, got observation "
                             f"space {policy.observation_space} and features {self.features.shape}")
        self.clock = MusicClock()

    def predict(
        self,
        observation: np.ndarray,
        state: tuple | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple | None]:
        """``observation`` ``(N, D + state_dim)`` → the wrapped policy's actions for ``[m_frame ; s]``."""
        if song_starts(episode_start):
            self.clock.reset()
        frame = self.clock.tick()
        observation = np.asarray(observation, dtype=np.float32).reshape(-1, np.shape(observation)[-1])
        music = np.repeat(self.features[frame][None], len(observation), axis=0)
        raw = dancer_observation(music, observation[:, observation.shape[1] - self.state_dim :])
        return self.policy.predict(raw, state=state, episode_start=episode_start, deterministic=deterministic)
