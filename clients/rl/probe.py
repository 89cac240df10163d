"""How a reward model scores scripted CartPole motions: ``python -m clients.rl.probe --reward-model DIR``.

Before an hour of RL, this says whether the reward can teach CartPole beat timing at all. Each
scripted motion is performed to each song and scored frame by frame with the reward model (in this
process, as `LocalRewardModel` scores for ``train --reward-model``), and its kinematic beats are
scored against the music's as in Table 1. The two push motions are the same motion half a beat
apart; if the one whose kinematic beats land on the music's beats does not earn clearly more
similarity, PPO has no timing signal to follow on this agent.

Motions start at rest with the pole hanging down. A push drives the cart ``PUSH_FRAMES`` frames
one way and as long back, which moves it and stops it again; the direction alternates from beat
to beat. Between pushes the cart holds still at the centre (each step pushes against its velocity
and its offset), which is as still as a two-action cart can be.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from clients.rl.dance import frame_similarity
from clients.rl.envs.cartpole import DancingCartPoleEnv
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import MusicLibraryError, audio_files, keep_split
from clients.rl.reward_client import ServiceError, TrackInfo
from dance.metrics import beat_align_score, beat_f1, kinematic_beats, note_frames

PUSH_FRAMES = 4

Controller = Callable[[int, np.ndarray, np.random.Generator], int]
"""Action at frame ``t`` from the env's observation ``(x, x_dot, cos, sin, omega)``."""


def hold_still(state: np.ndarray) -> int:
    """The push against the cart's velocity and its offset from the centre, and with the pole's
    swing, which damps a hanging pole (without that term the jitter makes it swing ever wider)."""
    return int(-2.0 * state[0] - state[1] + 0.5 * state[4] > 0)


def push_controller(beats: np.ndarray, centre: float) -> Controller:
    """A push and back centred ``centre`` beats after each beat (0 = on the beat, 0.5 = half-way
    to the next), alternating left and right from beat to beat; `hold_still` in between."""
    period = float(np.median(np.diff(beats))) if len(beats) > 1 else 30.0
    first = float(beats[0]) if len(beats) else 0.0

    def act(t: int, state: np.ndarray, rng: np.random.Generator) -> int:
        # Frames into the push of the nearest push centre (rounded: float steps must not shift a frame).
        beat, since = divmod(round(t - first - centre * period + PUSH_FRAMES, 6), period)
        offset = since if since < period / 2 else since - period
        direction = 1 if int(beat + (since >= period / 2)) % 2 == 0 else 0
        if 0 <= offset < PUSH_FRAMES:
            return direction
        if PUSH_FRAMES <= offset < 2 * PUSH_FRAMES:
            return 1 - direction
        return hold_still(state)

    return act


def motions(beats: np.ndarray) -> dict[str, Controller]:
    """The scripted motions, by the name the report gives them."""
    return {
        "push centred between beats": push_controller(beats, 0.5),
        "push centred on each beat": push_controller(beats, 0.0),
        "hold still": lambda t, state, rng: hold_still(state),
        "random push every step": lambda t, state, rng: int(rng.integers(2)),
    }


@dataclass(frozen=True)
class Scored:
    """One scripted dance: mean similarity, Beat F1@1/16, BeatAlign, times it left the view."""

    similarity: float
    f1_16: float
    align: float
    restarts: int


def perform(controller: Controller, frames: int, frame_size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """Frames ``(T, S, S, 3)`` uint8, speeds ``(T,)`` and restarts of a scripted CartPole dance."""
    env = DancingCartPoleEnv(frame_size=frame_size)
    rng = np.random.default_rng(seed)
    state, info = env.reset(seed=seed, options={"pole": "down"})
    video, speeds, restarts = [info["frame"]], [info["speed"]], 0
    for t in range(1, frames):
        state, _, left_view, _, info = env.step(controller(t, state, rng))
        if left_view:
            restarts += 1
            state, info = env.reset(seed=seed + t, options={"pole": "down"})
        video.append(info["frame"])
        speeds.append(info["speed"])
    env.close()
    return np.stack(video), np.asarray(speeds), restarts


def score(model: LocalRewardModel, track: TrackInfo, video: np.ndarray, speeds: np.ndarray, restarts: int) -> Scored:
    """The reward model's mean similarity over the dance's frame pairs, and its Table 1 Beat scores."""
    similarity = frame_similarity(model, video, track.track_id)
    motion, music = kinematic_beats(speeds), track.beats[track.beats < len(video)]
    f1 = beat_f1(motion, music, note_frames(track.bpm, 0.25, track.fps))[2] if track.bpm > 0 else 0.0
    return Scored(float(np.mean(similarity)), float(f1), float(beat_align_score(motion, music)), restarts)


def probe(model: LocalRewardModel, songs: Sequence[Path], seconds: float, frame_size: int, progress: bool = True) -> dict[str, list[Scored]]:
    """Every motion performed to every song: ``{motion name: [Scored per song]}``."""
    results: dict[str, list[Scored]] = {}
    for song in tqdm(list(songs), desc="probing", unit="song", disable=not progress):
        track = model.register_track(song)
        frames = min(track.frames, int(seconds * track.fps))
        for name, controller in motions(track.beats).items():
            results.setdefault(name, []).append(score(model, track, *perform(controller, frames, frame_size)))
    return results


def report(results: dict[str, list[Scored]], songs: Sequence[Path], model_dir: str) -> str:
    """A markdown table of means over the songs."""
    lines = [f"Scripted CartPole motions scored by {model_dir} on {len(songs)} songs ({', '.join(s.name for s in songs)}):", "",
             "| motion | similarity | Beat F1@1/16 | BeatAlign | left the view |", "| --- | --- | --- | --- | --- |"]
    for name, scored in results.items():
        lines.append(f"| {name} | {np.mean([s.similarity for s in scored]):.3f} | {np.mean([s.f1_16 for s in scored]):.3f} | "
                     f"{np.mean([s.align for s in scored]):.3f} | {np.mean([s.restarts for s in scored]):.1f} |")
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m clients.rl.probe", description=__doc__.split("\n\n")[0])
    parser.add_argument("--reward-model", required=True, help="exported reward model folder (flow_encoder.onnx, music_encoder.onnx)")
    parser.add_argument("--music", default="demo-out/corpus/music", help="folder of songs (default: %(default)s)")
    parser.add_argument("--store", default="demo-out/store", help="extracted store: only its held-out (test) songs are used when it lists them (default: %(default)s)")
    parser.add_argument("--songs", type=int, default=4, help="at most this many songs (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=20.0, help="seconds of each song (default: %(default)s)")
    parser.add_argument("--frame-size", type=int, default=64, help="frame side the reward model sees, as in training (default: %(default)s)")
    parser.add_argument("--out", type=Path, help="also write the table to this markdown file")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.songs < 1 or args.seconds < 1 or args.frame_size < 16:
        print("error: --songs and --seconds must be at least 1 and --frame-size at least 16", file=sys.stderr)
        return 2
    try:
        songs = keep_split(audio_files(args.music), args.store, "test")[: args.songs]
        with LocalRewardModel(args.reward_model) as model:
            text = report(probe(model, songs, args.seconds, args.frame_size), songs, args.reward_model)
    except (MusicLibraryError, ServiceError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
