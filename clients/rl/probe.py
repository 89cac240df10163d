"""How a reward model scores scripted CartPole or UR5e arm dances: ``python -m clients.rl.probe [--agent ur5] --reward-model DIR``.

Before an hour of RL, this says whether the reward can teach an agent beat timing at all. Each
scripted dance is performed to each song and scored frame by frame with the reward model (in this
process, as `LocalRewardModel` scores for ``train --reward-model``), and its kinematic beats are
scored against the music's as in Table 1.

The posed dances move the cart and pole the way the synthetic dancers move: from key pose to key
pose, eased so that the motion stops on each key, alternating sides. Their frames are drawn from
the scripted state (posed, not pushed), so they ask whether the reward can tell the timing, not
whether a policy can reach it. Keys on the beats and keys half a beat late are the same motion
shifted; each is danced starting to either side, since the reward may also care which way the cart
moves on which beat of the bar (a policy sees the music embedding and can learn that too). If the
best on-beat dance does not earn clearly more similarity than the best late one, RL (PPO, SAC) has
no timing signal to follow on this agent. CartPole's holding still and random pushes run through the
physics.

The UR5e arm (``--agent ur5``) dances the same way: its six joints ease from robosuite's default
pose to a key offset (`ARM_KEY`) on one side and its negative on the other, drawn with
`DancingUR5eEnv.draw_pose`, its speed the norm of the joint velocities as in the env. Its
references are posed too: holding the default pose, and a random jitter about it every frame.
There is no physics to leave the view; the count is of frames with a link below the base, which
the env penalises, so that a dance the reward likes but the env punishes would show.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from clients.rl.envs.cartpole import FPS, DancingCartPoleEnv, cartpole_speed, draw_cartpole
from clients.rl.envs.ur5e import FPS as UR5E_FPS
from clients.rl.envs.ur5e import DancingUR5eEnv
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import MusicLibraryError, audio_files, keep_split
from clients.rl.rollouts import frame_similarity
from dance.data.synth_dancer import interpolate_poses
from dance.metrics import beat_align_score, beat_f1, kinematic_beats, note_frames
from flowdance_client import ServiceError, TrackInfo

KEY_X = 0.3
"""Metres from the centre to each side's key position of the cart."""
KEY_SWING = 0.4
"""Radians the pole swings out from hanging straight down at each key."""
POLE_LENGTH = 1.0
ARM_KEY = np.array([0.4, 0.3, -0.3, 0.3, 0.0, 0.0])
"""Radians the arm joints (shoulder pan, shoulder lift, elbow, wrists 1-3) move from robosuite's
default pose at a key to the right (the left key is the negative): the arm turns about its base
while the upper arm and forearm counter-rotate and the wrist tips, and the gripper sways 11 cm
(6 px at 64 px) to that side of the image. Shoulder lift or elbow alone at +0.3 would take a link
below the base; counter-rotated as here, every link stays at least 5 cm above it."""
ARM_JITTER = 0.05
"""Half-width in radians of the uniform random offset of each arm joint from the default pose,
drawn anew every frame: about a pixel of gripper motion at 64 px."""

Controller = Callable[[int, np.ndarray, np.random.Generator], int]
"""Action at frame ``t`` from the env's observation ``(x, x_dot, cos, sin, omega)``."""

Dance = Callable[[int, int], tuple[np.ndarray, np.ndarray, int]]
"""``(frames, frame_size)`` -> video ``(T, S, S, 3)`` uint8, kinematic speed ``(T,)``, faults:
times CartPole left the view, or frames with a UR5e link below the base."""


def hold_still(state: np.ndarray) -> int:
    """The push against the cart's velocity and its offset from the centre, and with the pole's
    swing, which damps a hanging pole (without that term the jitter makes it swing ever wider)."""
    return int(-2.0 * state[0] - state[1] + 0.5 * state[4] > 0)


def posed_offsets(beats: np.ndarray, frames: int, delay: float, first: int, key: np.ndarray) -> np.ndarray:
    """Offsets ``(T, D)`` from a rest pose of a dance with one key per beat, ``delay`` beats after
    it (0 = on the beat): ``key (D,)`` times side ``first`` (+1 right, -1 left) on the first key,
    alternating after; cosine-eased from the rest pose at frame 0, so the motion stops on every key."""
    period = float(np.median(np.diff(beats))) if len(beats) > 1 else 30.0
    keys = np.asarray(beats, dtype=np.float64) + delay * period
    keys = keys[(keys > 0) & (keys < frames + period)]
    sides = first * (-1.0) ** np.arange(len(keys))
    poses = np.concatenate([np.zeros((1, len(key))), sides[:, None] * key])
    # Key times in frames: interpolate_poses samples at t = 0, 1, 2, ... when fps is 1.
    return interpolate_poses(np.concatenate([[0.0], keys]), poses, frames, fps=1.0)


def posed_states(beats: np.ndarray, frames: int, delay: float, first: int) -> tuple[np.ndarray, np.ndarray]:
    """Cart position ``x (T,)`` in metres and pole angle ``theta (T,)`` (pi = hanging) of the
    `posed_offsets` dance whose keys put the cart `KEY_X` and the pole's swing `KEY_SWING` out."""
    state = posed_offsets(beats, frames, delay, first, np.array([KEY_X, KEY_SWING]))
    return state[:, 0], math.pi + state[:, 1]


def posed_dance(beats: np.ndarray, delay: float, first: int) -> Dance:
    """`posed_states` drawn as the env draws them, with the env's kinematic speed."""

    def perform(frames: int, frame_size: int) -> tuple[np.ndarray, np.ndarray, int]:
        x, theta = posed_states(beats, frames, delay, first)
        video = np.stack([draw_cartpole(xi, ti, POLE_LENGTH, frame_size, frame_size) for xi, ti in zip(x, theta)])
        x_dot, theta_dot = (np.gradient(v) * FPS for v in (x, theta))
        return video, cartpole_speed(x_dot, theta, theta_dot, POLE_LENGTH), 0

    return perform


def pushed_dance(controller: Controller, seed: int = 0) -> Dance:
    """A dance through the env's physics: the pole starts hanging at rest; leaving the view restarts."""

    def perform(frames: int, frame_size: int) -> tuple[np.ndarray, np.ndarray, int]:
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

    return perform


@functools.cache
def posing_env(frame_size: int) -> DancingUR5eEnv:
    """One UR5e env per frame size for all posed arm dances: building robosuite's scene takes
    seconds, posing and drawing the arm a few milliseconds."""
    env = DancingUR5eEnv(frame_size=frame_size)
    env.reset(seed=0)
    return env


def arm_dance(offsets: Callable[[int], np.ndarray]) -> Dance:
    """The arm posed at the default pose plus ``offsets(frames)`` ``(T, 6)`` radians, drawn without physics."""

    def perform(frames: int, frame_size: int) -> tuple[np.ndarray, np.ndarray, int]:
        env = posing_env(frame_size)
        joints = env.rest_pose + offsets(frames)
        video, below = [], 0
        for pose in joints:
            video.append(env.draw_pose(pose))
            below += env.lowest_link_height() < 0
        return np.stack(video), np.linalg.norm(np.gradient(joints, axis=0) * UR5E_FPS, axis=1), below

    return perform


def ur5_dances(beats: np.ndarray) -> dict[str, Dance]:
    """The scripted UR5e arm dances, by the name the report gives them."""
    posed = lambda delay, first: arm_dance(lambda frames: posed_offsets(beats, frames, delay, first, ARM_KEY))
    return {
        "posed, keys on the beats, first to the left": posed(0.0, -1),
        "posed, keys on the beats, first to the right": posed(0.0, 1),
        "posed, keys half a beat late, first to the left": posed(0.5, -1),
        "posed, keys half a beat late, first to the right": posed(0.5, 1),
        "posed, holding still": arm_dance(lambda frames: np.zeros((frames, len(ARM_KEY)))),
        # Seeded alike on every song, as the CartPole's random pushes are.
        "posed, random joint jitter every frame": arm_dance(
            lambda frames: np.random.default_rng(0).uniform(-ARM_JITTER, ARM_JITTER, (frames, len(ARM_KEY)))),
    }


def cartpole_dances(beats: np.ndarray) -> dict[str, Dance]:
    """The scripted CartPole dances, by the name the report gives them."""
    return {
        "posed, keys on the beats, first to the left": posed_dance(beats, 0.0, -1),
        "posed, keys on the beats, first to the right": posed_dance(beats, 0.0, 1),
        "posed, keys half a beat late, first to the left": posed_dance(beats, 0.5, -1),
        "posed, keys half a beat late, first to the right": posed_dance(beats, 0.5, 1),
        "pushed, holding still": pushed_dance(lambda t, state, rng: hold_still(state)),
        "pushed, a random push every step": pushed_dance(lambda t, state, rng: int(rng.integers(2))),
    }


@dataclass(frozen=True)
class Agent:
    """What ``--agent`` picks: the agent's name in the report, its dances, and its faults' column."""

    title: str
    dances: Callable[[np.ndarray], dict[str, Dance]]
    faults: str


AGENTS = {
    "cartpole": Agent("CartPole", cartpole_dances, "left the view"),
    "ur5": Agent("UR5e arm", ur5_dances, "frames below the base"),
}


def dances(beats: np.ndarray, agent: str) -> dict[str, Dance]:
    """The scripted dances of ``agent`` (a key of `AGENTS`) to a song with these beat frames."""
    return AGENTS[agent].dances(beats)


@dataclass(frozen=True)
class Scored:
    """One scripted dance: mean similarity, Beat F1@1/16, BeatAlign, faults (see `Dance`)."""

    similarity: float
    f1_16: float
    align: float
    faults: int


def score(model: LocalRewardModel, track: TrackInfo, video: np.ndarray, speeds: np.ndarray, faults: int) -> Scored:
    """The reward model's mean similarity over the dance's frame pairs, and its Table 1 Beat scores."""
    similarity = frame_similarity(model, video, track.track_id)
    motion, music = kinematic_beats(speeds), track.beats[track.beats < len(video)]
    f1 = beat_f1(motion, music, note_frames(track.bpm, 0.25, track.fps))[2] if track.bpm > 0 else 0.0
    return Scored(float(np.mean(similarity)), float(f1), float(beat_align_score(motion, music)), faults)


def probe(model: LocalRewardModel, songs: Sequence[Path], seconds: float, frame_size: int, agent: str,
          progress: bool = True) -> dict[str, list[Scored]]:
    """Every dance of ``agent`` performed to every song: ``{dance name: [Scored per song]}``."""
    results: dict[str, list[Scored]] = {}
    for song in tqdm(list(songs), desc="probing", unit="song", disable=not progress):
        track = model.register_track(song)
        frames = min(track.frames, int(seconds * track.fps))
        for name, perform in dances(track.beats, agent).items():
            results.setdefault(name, []).append(score(model, track, *perform(frames, frame_size)))
    return results


def report(results: dict[str, list[Scored]], songs: Sequence[Path], model_dir: str, agent: str) -> str:
    """A markdown table of means over the songs."""
    lines = [f"Scripted {AGENTS[agent].title} dances scored by {model_dir} on {len(songs)} songs ({', '.join(s.name for s in songs)}):", "",
             f"| scripted dance | similarity | Beat F1@1/16 | BeatAlign | {AGENTS[agent].faults} |", "| --- | --- | --- | --- | --- |"]
    for name, scored in results.items():
        lines.append(f"| {name} | {np.mean([s.similarity for s in scored]):.3f} | {np.mean([s.f1_16 for s in scored]):.3f} | "
                     f"{np.mean([s.align for s in scored]):.3f} | {np.mean([s.faults for s in scored]):.1f} |")
    best = best_side_similarity(results)
    if best:
        lines += ["", "Similarity of the better side on each song (what a policy that picks the side can earn): "
                  + "; ".join(f"{timing}: {value:.3f}" for timing, value in best.items()) + "."]
    return "\n".join(lines) + "\n"


def best_side_similarity(results: dict[str, list[Scored]]) -> dict[str, float]:
    """For each posed timing, the mean over songs of the higher similarity of its two sides."""
    sides: dict[str, list[list[float]]] = {}
    for name, scored in results.items():
        timing, found, _ = name.partition(", first to the ")
        if found:
            sides.setdefault(timing, []).append([s.similarity for s in scored])
    return {timing: float(np.mean(np.max(values, axis=0))) for timing, values in sides.items() if len(values) == 2}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m clients.rl.probe", description=__doc__.split("\n\n")[0])
    parser.add_argument("--agent", choices=sorted(AGENTS), default="cartpole", help="which agent dances (default: %(default)s)")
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
            text = report(probe(model, songs, args.seconds, args.frame_size, args.agent), songs, args.reward_model, args.agent)
    except (MusicLibraryError, ServiceError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
