"""Perform a whole song with a trained policy: ``python -m clients.rl.dance --policy CKPT --audio FILE --out DIR``.

Writes ``dance.mp4`` (the agent's frames at 60 FPS with the music muxed in), ``speed.png`` (kinematic
speed with kinematic beats against the music beats, paper Fig. 4), ``metrics.json`` (the Table 1
scores of `dance.metrics.motion_music_scores`) and ``dance_config.yaml``; with ``--gif PATH`` also a
short looping GIF of the marked frames (the README's pictures).

The reusable parts are `clients.rl.rollouts` (policy + env + audio → `Performance`) and
`clients.rl.media` (the video and the plot).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import yaml

from clients.rl.config import ConfigError, service_api_key
from clients.rl.envs import UR5E_ID, resolve_env_id
from clients.rl.l1_flow_reward import RawMusicPolicy
from clients.rl.local_reward import reward_scorer
from clients.rl.media import MediaError, marked, plot_speed, write_gif, write_video
from clients.rl.model_identity import model_mismatch
from clients.rl.rollouts import DanceError, find_run_config, load_policy, perform, policy_file, run_folder
from dance.music import MusicError, music_features
from flowdance_client import ServiceError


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
    gif: str | None = None
    gif_start: float = 0.0
    gif_seconds: float = 5.0


def default_out(policy: Path, audio: Path) -> Path:
    """``<run>/dance/<song>``: beside the policy's run (or the policy), one folder per song."""
    return (run_folder(policy) or policy.parent) / "dance" / audio.stem


def dance(config: DanceConfig) -> dict[str, Any]:
    """Perform, then write the video, plot, metrics and config into ``config.out``; returns the metrics."""
    # A typo is said at once, not after waiting (up to --ready-timeout) for the reward service.
    policy_path = policy_file(Path(config.policy))
    if policy_path is None:
        raise DanceError(f"--policy {config.policy}: there is no such file (a model zip written by python -m clients.rl.train)")
    if not Path(config.audio).is_file():
        raise DanceError(f"--audio {config.audio}: there is no such file")
    run = find_run_config(policy_path)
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
        if run is None or run.reward != "l1-flow":
            problem = model_mismatch(run_folder(policy_path), client.model_info(), f"policy {policy_path}")
            if problem:
                raise DanceError(problem)
        performance = perform(
            policy, env_id, config.audio, client=client, frame_size=frame_size, video_size=config.video_size,
            seed=config.seed, deterministic=config.deterministic,
            env_options={"renderer": "mujoco"} if config.photoreal else None,
        )
    shown = marked(performance)
    write_video(shown, out / "dance.mp4")
    plot_speed(performance, out / "speed.png", title=f"{env_id} dancing to {Path(config.audio).name}")
    metrics = {"env": env_id, "policy": str(policy_path), "audio": str(config.audio), **performance.scores()}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    # The API key is a secret: never written next to the outputs.
    saved = dataclasses.replace(config, out=str(out), api_key=None)
    (out / "dance_config.yaml").write_text(yaml.safe_dump(dataclasses.asdict(saved), sort_keys=False))
    if config.gif:
        write_gif(shown, config.gif, start=config.gif_start, seconds=config.gif_seconds)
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
    parser.add_argument("--video-size", type=int, default=DanceConfig.video_size, help="side in pixels of the video frames; an odd one is padded by a pixel, as H.264 needs even sides (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the env's initial state (default: %(default)s)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions from the policy instead of taking its most likely one")
    parser.add_argument("--ready-timeout", type=float, default=DanceConfig.ready_timeout, help="seconds to wait for the reward service (default: %(default)s)")
    parser.add_argument("--photoreal", action="store_true",
                        help="UR5e: film the dance with robosuite's visual meshes (MuJoCo, MUJOCO_GL=egl; ~0.1 s a frame in "
                             "software) instead of the drawn frames it trained on; the similarity is then scored on those frames")
    parser.add_argument("--gif", metavar="PATH", help="also write a looping GIF (no sound, 20 FPS) of the marked frames to PATH")
    parser.add_argument("--gif-start", type=float, default=DanceConfig.gif_start, help="second of the dance the GIF starts at (default: %(default)s)")
    parser.add_argument("--gif-seconds", type=float, default=DanceConfig.gif_seconds, help="how long the GIF lasts (default: %(default)s)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = DanceConfig(
        policy=args.policy, audio=args.audio, out=args.out, env=args.env, reward_url=args.reward_url, reward_model=args.reward_model,
        api_key=args.api_key, frame_size=args.frame_size, video_size=args.video_size, seed=args.seed, deterministic=not args.stochastic,
        ready_timeout=args.ready_timeout, photoreal=args.photoreal, gif=args.gif, gif_start=args.gif_start, gif_seconds=args.gif_seconds,
    )
    if config.video_size < 16 or (config.frame_size is not None and config.frame_size < 16):
        print("error: --video-size and --frame-size must be at least 16", file=sys.stderr)
        return 2
    if config.gif and not (config.gif_start >= 0 and config.gif_seconds > 0):
        print("error: --gif-start must be at least 0 and --gif-seconds above 0", file=sys.stderr)
        return 2
    try:
        metrics = dance(config)
    except (DanceError, ConfigError, MediaError, MusicError, ServiceError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    beat = metrics["beat"]
    gif = f" and {config.gif}" if config.gif else ""
    print(f"wrote {metrics['out']}/dance.mp4, speed.png, metrics.json{gif}: beat F1@1/16 {beat['f1_16']:.3f}, BeatAlign {beat['align']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
