"""A trained policy (or any SB3-like ``predict``) dancing a whole song: `perform` and `rollout`, the
`Performance` they leave, and loading a policy with its training run's config.

Used by `python -m clients.rl.dance`, `clients.rl.evaluate`, `clients.rl.validation` and `clients.rl.probe`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from tqdm import tqdm

from clients.rl.algorithms import ALGORITHM_CLASSES, algorithm_for
from clients.rl.config import CONFIG_FILE, TrainConfig
from clients.rl.envs import make_dance_env
from clients.rl.envs.frames import resize_frame
from clients.rl.music_library import LibraryTrack, MusicLibrary
from clients.rl.reward_wrapper import dancer_observation
from dance.flow import get_backend
from dance.metrics import kinematic_beats, motion_music_scores
from dance.music import FPS, MusicFeatures, music_features
from flowdance_client import RewardScorer

REWARD_CHUNK = 64
"""Frame pairs per reward request when scoring a finished performance."""


class DanceError(RuntimeError):
    """A problem the user can fix (missing policy, unknown env); reported without a traceback."""


@dataclass
class Performance:
    """One performance of a song from its first music frame to its last.

    frames ``(T, H, W, 3)`` uint8 at `FPS`; speeds ``(T,)`` kinematic speed per frame: the env's
    ``info["speed"]`` (UR5e joint-velocity norm, CartPole cart + pole-tip speed, MuJoCo joint
    velocities; ``speed_source`` "env kinematics"), else the mean flow magnitude in px/frame; similarity ``(T - 1,)`` reward-model similarity of each step's frame pair;
    ``restarts``: frames at which the agent's episode ended early (e.g. CartPole left the view)
    and it was put back to continue the song; ``penalised``: steps on which the env gave its
    penalty (UR5e: a link below the base; CartPole: leaving the view).
    """

    frames: np.ndarray
    speeds: np.ndarray
    speed_source: str
    music: MusicFeatures
    similarity: np.ndarray
    restarts: list[int]
    audio: Path
    penalised: int = 0
    fps: float = FPS

    def kinematic_beats(self) -> np.ndarray:
        """``(B,)`` frames of the local minima of the kinematic speed (`dance.metrics.kinematic_beats`)."""
        return kinematic_beats(self.speeds)

    def scores(self) -> dict[str, Any]:
        """Table 1 scores plus the counts they rest on."""
        beats = self.kinematic_beats()
        return {
            **motion_music_scores(beats, self.music),
            "kinematic_beats": int(len(beats)),
            "music_beats": int(len(self.music.beats)),
            "music_peaks": int(len(self.music.peaks)),
            "bpm": float(self.music.bpm),
            "frames": int(len(self.frames)),
            "seconds": len(self.frames) / self.fps,
            "speed_source": self.speed_source,
            "similarity_mean": float(np.mean(self.similarity)) if len(self.similarity) else float("nan"),
            "restarts": list(self.restarts),
            "penalised_steps": int(self.penalised),
            "penalised_fraction": self.penalised / max(len(self.frames) - 1, 1),
        }


def perform(
    policy: BaseAlgorithm,
    env_id: str,
    audio: str | Path,
    *,
    client: RewardScorer,
    frame_size: int = 64,
    video_size: int = 256,
    seed: int = 0,
    deterministic: bool = True,
    progress: bool = True,
    env_options: dict[str, Any] | None = None,
) -> Performance:
    """Dance ``policy`` (trained on ``env_id``) to the whole of ``audio``.

    The song is registered with the reward service for its h^m; the env renders at
    ``video_size`` for the video and frames are scaled to ``frame_size`` (the training size)
    for the similarity and the flow-based speed. ``env_options`` go to the env's constructor
    (`make_dance_env`).
    """
    audio = Path(audio)
    music = music_features(audio)
    info = client.register_track(audio)
    library = MusicLibrary([LibraryTrack(info, audio, client.track_embeddings(info.track_id))])
    frames_total = min(library.tracks[info.track_id].frames, len(music.features))
    if frames_total < 2:
        raise DanceError(f"{audio} is too short to dance to ({frames_total} music frames)")
    env = make_dance_env(env_id, tracks=[(info.track_id, frames_total)], frame_size=video_size, max_steps=frames_total - 1,
                         env_options=env_options)
    try:
        run = rollout(policy, env, library, info.track_id, frames_total, seed=seed, deterministic=deterministic, progress=progress)
    finally:
        env.close()
    video = np.stack(run.frames)
    small = np.stack([resize_frame(f, frame_size, frame_size) for f in video])
    speed, source = run.speed(small)
    return Performance(video, speed, source, _trimmed(music, frames_total), frame_similarity(client, small, info.track_id), run.restarts,
                       audio, run.penalised)


@dataclass
class Rollout:
    """What one dance of a song left: ``frames`` (T of ``(H, W, 3)`` uint8), ``speeds`` (T of the
    env's ``info["speed"]``, None where it gives none), ``restarts`` and ``penalised`` as in `Performance`."""

    frames: list[np.ndarray]
    speeds: list[float | None]
    restarts: list[int]
    penalised: int

    def speed(self, frames: np.ndarray) -> tuple[np.ndarray, str]:
        """Kinematic speed ``(T,)`` and where it came from: the env's speeds, else the mean flow
        magnitude of ``frames`` ``(T, H, W, 3)`` (the rollout's frames at the training size)."""
        if all(s is not None for s in self.speeds):
            return np.asarray(self.speeds, dtype=np.float64), "env kinematics"
        return flow_speed(frames), "mean flow magnitude (px/frame)"


def rollout(
    policy: BaseAlgorithm, env: gym.Env, library: MusicLibrary, track_id: str, frames_total: int, *, seed: int = 0,
    deterministic: bool = True, progress: bool = False,
) -> Rollout:
    """Dance ``policy`` in ``env`` (`make_dance_env` with ``track_id`` among its tracks) from the
    song's first music frame to frame ``frames_total - 1``, putting the agent back where its
    episode ends early."""
    frames, speeds, restarts, penalised = [], [], [], 0
    state, step_info = env.reset(seed=seed, options={"track_id": track_id, "start": 0})
    frames.append(step_info["frame"])
    speeds.append(step_info.get("speed"))
    for music_frame in tqdm(range(1, frames_total), desc="dancing", unit="frame", disable=not progress):
        obs = dancer_observation(library.music_observation([track_id], [music_frame - 1]), state[None])
        action, _ = policy.predict(obs, deterministic=deterministic)
        state, _, terminated, truncated, step_info = env.step(action[0])
        frames.append(step_info["frame"])
        speeds.append(step_info.get("speed"))
        penalised += step_info.get("penalty", 0.0) < 0
        if terminated and music_frame < frames_total - 1:
            restarts.append(music_frame)
            state, _ = env.reset(options={"track_id": track_id, "start": music_frame})
    return Rollout(frames, speeds, restarts, int(penalised))


def flow_speed(frames: np.ndarray) -> np.ndarray:
    """Mean optical-flow magnitude (OpenCV DIS) of each frame from the one before: ``(T,)``, row 0 = row 1."""
    flow = get_backend("dis").estimate(frames[:-1], frames[1:])
    magnitude = np.linalg.norm(flow, axis=1).mean(axis=(1, 2))
    return np.concatenate([magnitude[:1], magnitude]).astype(np.float64)


def frame_similarity(client: RewardScorer, frames: np.ndarray, track_id: str) -> np.ndarray:
    """Reward-model similarity ``(T - 1,)`` of each frame pair of ``frames (T, H, W, 3)`` against the
    track's music at the pair's second frame, in requests of `REWARD_CHUNK` pairs."""
    pairs = np.stack([frames[:-1], frames[1:]], axis=1)
    scores = []
    for start in range(0, len(pairs), REWARD_CHUNK):
        chunk = pairs[start : start + REWARD_CHUNK]
        music_frames = np.arange(start + 1, start + 1 + len(chunk))
        scores.append(client.reward(frames=chunk, track_ids=[track_id] * len(chunk), track_frames=music_frames).similarity)
    return np.concatenate(scores).astype(np.float64)


def _trimmed(music: MusicFeatures, frames: int) -> MusicFeatures:
    """Music and motion trimmed to the shorter (internals.md time base)."""
    return dataclasses.replace(
        music, features=music.features[:frames], beats=music.beats[music.beats < frames], peaks=music.peaks[music.peaks < frames]
    )


def run_folder(policy: Path) -> Path | None:
    """The training run a policy belongs to: the folder with ``config.yaml`` next to it or one up (``checkpoints/``)."""
    return next((folder for folder in (policy.parent, policy.parent.parent) if (folder / CONFIG_FILE).is_file()), None)


def policy_file(policy: Path) -> Path | None:
    """The zip SB3 loads for ``policy``: the file itself, or ``policy.zip`` as SB3 completes a name
    without the suffix; None when neither is a file."""
    return next((path for path in (policy, Path(f"{policy}.zip")) if path.is_file()), None)


def find_run_config(policy: Path) -> TrainConfig | None:
    """The training ``config.yaml`` of the policy's run (`run_folder`), if any."""
    folder = run_folder(policy)
    return TrainConfig.load(folder / CONFIG_FILE) if folder is not None else None


def load_policy(policy: Path, env_id: str, run: TrainConfig | None) -> BaseAlgorithm:
    """Load a PPO/SAC zip. The algorithm is the one whose policy class the zip names, so a policy
    copied away from its run's config.yaml loads too; a zip that names neither falls back to the
    run's config or the env's action space."""
    if not policy.is_file():
        raise DanceError(f"policy {policy} does not exist")
    from stable_baselines3.common.save_util import load_from_zip_file

    saved = load_from_zip_file(policy, load_data=True, device="cpu")[0] or {}
    policy_class = saved.get("policy_class")
    for cls in ALGORITHM_CLASSES.values():
        if isinstance(policy_class, type) and issubclass(policy_class, cls.policy_aliases["MlpPolicy"]):
            return cls.load(policy, device="cpu")
    probe = make_dance_env(env_id)
    try:
        algo = algorithm_for(run or TrainConfig(env=env_id), probe.action_space)
    finally:
        probe.close()
    return ALGORITHM_CLASSES[algo].load(policy, device="cpu")
