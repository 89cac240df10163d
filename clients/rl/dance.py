"""Perform a whole song with a trained policy: ``python -m clients.rl.dance --policy CKPT --audio FILE --out DIR``.

Writes ``dance.mp4`` (the agent's frames at 60 FPS with the music muxed in), ``speed.png`` (kinematic
speed with kinematic beats against the music beats, paper Fig. 4), ``metrics.json`` (the Table 1
scores of `dance.metrics.motion_music_scores`) and ``dance_config.yaml``.

`perform` is the reusable part: policy + env + audio → `Performance`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from stable_baselines3.common.base_class import BaseAlgorithm
from tqdm import tqdm

from clients.rl.algorithms import ALGORITHM_CLASSES, algorithm_for
from clients.rl.config import CONFIG_FILE, ConfigError, TrainConfig, service_api_key
from clients.rl.envs import UR5E_ID, make_dance_env, resolve_env_id
from clients.rl.envs.frames import resize_frame
from clients.rl.l1_flow_reward import RawMusicPolicy
from clients.rl.local_reward import reward_scorer
from clients.rl.music_library import LibraryTrack, MusicLibrary
from clients.rl.reward_wrapper import dancer_observation
from dance.flow import get_backend
from dance.metrics import kinematic_beats, motion_music_scores
from dance.music import FPS, MusicError, MusicFeatures, music_features
from flowdance_client import RewardScorer, ServiceError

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


def write_video(performance: Performance, path: str | Path) -> Path:
    """H.264 MP4 of the frames at 60 FPS with the song muxed in as AAC (imageio-ffmpeg's binary).

    The file lasts exactly as long as the frames: a longer song is cut, and a song shorter by
    the last partial music frame does not cost the last video frame (as ``-shortest`` would).
    """
    import imageio_ffmpeg

    path = Path(path)
    height, width = performance.frames.shape[1:3]
    writer = imageio_ffmpeg.write_frames(
        str(path), (width, height), fps=performance.fps, audio_path=str(performance.audio), audio_codec="aac",
        macro_block_size=1, output_params=["-t", f"{len(performance.frames) / performance.fps:.4f}"], ffmpeg_log_level="error",
    )
    writer.send(None)
    for frame in performance.frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()
    return path


def media_streams(path: str | Path) -> list[str]:
    """Stream kinds (``"Video"``, ``"Audio"``) in a media file, read from ``ffmpeg -i``'s report."""
    import imageio_ffmpeg

    report = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True, text=True).stderr
    return re.findall(r"Stream #\d+:\d+.*?: (Video|Audio):", report)


def plot_speed(performance: Performance, path: str | Path, title: str = "") -> Path:
    """Fig. 4: kinematic speed (grey), kinematic beats (dashed grey) and music beats (red) over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seconds = np.arange(len(performance.speeds)) / performance.fps
    fig, ax = plt.subplots(figsize=(12, 3.5))
    for i, beat in enumerate(performance.music.beats / performance.fps):
        ax.axvline(beat, color="tab:red", linewidth=1.2, alpha=0.8, label="music beat" if i == 0 else None)
    for i, beat in enumerate(performance.kinematic_beats() / performance.fps):
        ax.axvline(beat, color="grey", linestyle="--", linewidth=0.9, label="kinematic beat" if i == 0 else None)
    ax.plot(seconds, performance.speeds, color="dimgrey", linewidth=1.2, label=f"kinematic speed ({performance.speed_source})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed")
    ax.set_xlim(0, seconds[-1] if len(seconds) > 1 else 1)
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


@dataclass
class DanceConfig:
    """What `python -m clients.rl.dance` was asked to do; saved as ``dance_config.yaml`` with its outputs."""

    policy: str
    audio: str
    out: str | None = None
    env: str | None = None
    reward_url: str = "http://127.0.0.1:8000"
    reward_model: str | None = None
    api_key: str | None = None
    frame_size: int | None = None
    video_size: int = 256
    seed: int = 0
    deterministic: bool = True
    ready_timeout: float = 60.0
    photoreal: bool = False


def run_folder(policy: Path) -> Path | None:
    """The training run a policy belongs to: the folder with ``config.yaml`` next to it or one up (``checkpoints/``)."""
    return next((folder for folder in (policy.parent, policy.parent.parent) if (folder / CONFIG_FILE).is_file()), None)


def find_run_config(policy: Path) -> TrainConfig | None:
    """The training ``config.yaml`` of the policy's run (`run_folder`), if any."""
    folder = run_folder(policy)
    return TrainConfig.load(folder / CONFIG_FILE) if folder is not None else None


def default_out(policy: Path, audio: Path) -> Path:
    """``<run>/dance/<song>``: beside the policy's run (or the policy), one folder per song."""
    return (run_folder(policy) or policy.parent) / "dance" / audio.stem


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


def dance(config: DanceConfig) -> dict[str, Any]:
    """Perform, then write the video, plot, metrics and config into ``config.out``; returns the metrics."""
    policy_path = Path(config.policy)
    run = find_run_config(policy_path) if policy_path.is_file() else None
    env_id = config.env or (run.env if run else None)
    if env_id is None:
        raise DanceError(f"no training config.yaml next to {policy_path}: say which env it dances with --env")
    try:
        policy = load_policy(policy_path, env_id, run)
    except gym.error.Error as exc:
        raise DanceError(f"cannot make env {env_id!r}: {exc}") from exc
    if run is not None and run.reward == "l1-flow":
        # A w/o RM policy was trained on the raw music features, not on h^m.
        try:
            policy = RawMusicPolicy(policy, music_features(config.audio).features)
        except MusicError as exc:
            raise DanceError(str(exc)) from exc
    frame_size = config.frame_size or (run.frame_size if run else 64)
    if config.photoreal and resolve_env_id(env_id) != UR5E_ID:
        raise DanceError(f"--photoreal renders the UR5e's meshes; {env_id} has no other renderer")
    out = Path(config.out) if config.out else default_out(policy_path, Path(config.audio))
    out.mkdir(parents=True, exist_ok=True)
    api_key = service_api_key(config.api_key)
    with reward_scorer(config.reward_model, config.reward_url, api_key) as client:
        client.wait_ready(timeout=config.ready_timeout)
        performance = perform(
            policy, env_id, config.audio, client=client, frame_size=frame_size, video_size=config.video_size,
            seed=config.seed, deterministic=config.deterministic,
            env_options={"renderer": "mujoco"} if config.photoreal else None,
        )
    write_video(performance, out / "dance.mp4")
    plot_speed(performance, out / "speed.png", title=f"{env_id} dancing to {Path(config.audio).name}")
    metrics = {"env": env_id, "policy": str(policy_path), "audio": str(config.audio), **performance.scores()}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    # The API key is a secret: never written next to the outputs.
    saved = dataclasses.replace(config, out=str(out), api_key=None)
    (out / "dance_config.yaml").write_text(yaml.safe_dump(dataclasses.asdict(saved), sort_keys=False))
    return {**metrics, "out": str(out)}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m clients.rl.dance", description=__doc__.split("\n\n")[0] + " Needs the reward service running, or --reward-model.")
    parser.add_argument("--policy", required=True, help="a model zip written by python -m clients.rl.train (model.zip or a checkpoint)")
    parser.add_argument("--audio", required=True, help="the song: any audio file librosa reads (wav, flac, ogg, mp3)")
    parser.add_argument("--out", help="folder for dance.mp4, speed.png, metrics.json (default: <the policy's run folder>/dance/<song name>)")
    parser.add_argument("--env", help="env the policy dances in (default: the env in the training config.yaml next to the policy)")
    parser.add_argument("--reward-url", default=DanceConfig.reward_url, help="reward service URL (default: %(default)s)")
    parser.add_argument("--reward-model", help="exported reward model folder to score with in this process instead of the reward service")
    parser.add_argument("--api-key", help="API key of the reward service (default: $FLOWDANCE_API_KEY); never written to a file")
    parser.add_argument("--frame-size", type=int, help="frame side the similarity is scored at (default: the training frame size)")
    parser.add_argument("--video-size", type=int, default=DanceConfig.video_size, help="side in pixels of the video frames (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the env's initial state (default: %(default)s)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions from the policy instead of taking its most likely one")
    parser.add_argument("--ready-timeout", type=float, default=DanceConfig.ready_timeout, help="seconds to wait for the reward service (default: %(default)s)")
    parser.add_argument("--photoreal", action="store_true",
                        help="UR5e: film the dance with robosuite's visual meshes (MuJoCo, MUJOCO_GL=egl; ~0.1 s a frame in "
                             "software) instead of the drawn frames it trained on; the similarity is then scored on those frames")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = DanceConfig(
        policy=args.policy, audio=args.audio, out=args.out, env=args.env, reward_url=args.reward_url, reward_model=args.reward_model,
        api_key=args.api_key, frame_size=args.frame_size, video_size=args.video_size, seed=args.seed, deterministic=not args.stochastic,
        ready_timeout=args.ready_timeout, photoreal=args.photoreal,
    )
    if config.video_size < 16 or (config.frame_size is not None and config.frame_size < 16):
        print("error: --video-size and --frame-size must be at least 16", file=sys.stderr)
        return 2
    try:
        metrics = dance(config)
    except (DanceError, ConfigError, MusicError, ServiceError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    beat = metrics["beat"]
    print(f"wrote {metrics['out']}/dance.mp4, speed.png, metrics.json: beat F1@1/16 {beat['f1_16']:.3f}, BeatAlign {beat['align']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
