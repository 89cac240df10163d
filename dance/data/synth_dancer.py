"""Synthetic "human" dancers: a 2-D articulated figure that dances on the beats of a track.

A dance is a sequence of key poses placed on beat times; between keys the pose eases in and out
(cosine), so joint speed falls to zero on every key and kinematic beats land on music beats.
Key-pose amplitude follows the track's loudness and the beat's accent. Each genre has its own
move vocabulary; phrases start on the downbeat, and a phrase now and then doubles its keys onto
off-beats for variety.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

FPS = 60

JOINTS = (
    "head", "neck", "pelvis",
    "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
    "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle",
)  # fmt: skip
N_JOINTS = len(JOINTS)
_J = {name: i for i, name in enumerate(JOINTS)}

# Pose vector: root offset (torso lengths, y down), torso lean and head tilt (rad), then per limb
# the angle away from hanging straight down (positive = outward) and the bend of its second joint.
POSE = ("root_x", "root_y", "torso", "head", "l_shoulder", "l_elbow", "r_shoulder", "r_elbow",
        "l_hip", "l_knee", "r_hip", "r_knee")  # fmt: skip
N_POSE = len(POSE)
_P = {name: i for i, name in enumerate(POSE)}
REST = np.zeros(N_POSE)
REST[[_P["l_shoulder"], _P["r_shoulder"]]] = 0.25
REST[[_P["l_elbow"], _P["r_elbow"]]] = 0.3
REST[[_P["l_hip"], _P["r_hip"]]] = 0.08
REST[[_P["l_knee"], _P["r_knee"]]] = 0.05


def _pose(**deltas: float) -> np.ndarray:
    delta = np.zeros(N_POSE)
    for name, value in deltas.items():
        delta[_P[name]] = value
    return delta


# A move is a cycle of key-pose offsets from REST, one per key time.
MOVES: dict[str, tuple[np.ndarray, ...]] = {
    "bounce": (_pose(root_y=0.16, l_knee=0.5, r_knee=0.5, l_hip=0.1, r_hip=0.1), _pose()),
    "arm_swing": (_pose(l_shoulder=1.3, r_shoulder=-0.2, torso=0.08), _pose(l_shoulder=-0.2, r_shoulder=1.3, torso=-0.08)),
    "arms_up": (_pose(l_shoulder=2.3, r_shoulder=2.3, l_elbow=-0.2, r_elbow=-0.2, root_y=-0.05), _pose(l_shoulder=0.3, r_shoulder=0.3, root_y=0.06)),
    "sway": (_pose(root_x=0.3, torso=0.22, head=-0.2, l_shoulder=0.3), _pose(root_x=-0.3, torso=-0.22, head=0.2, r_shoulder=0.3)),
    "kick": (_pose(r_hip=1.0, r_knee=-0.1, l_shoulder=0.6), _pose(), _pose(l_hip=1.0, l_knee=-0.1, r_shoulder=0.6), _pose()),
    "twist": (_pose(torso=0.3, l_shoulder=0.9, r_elbow=1.1), _pose(torso=-0.3, r_shoulder=0.9, l_elbow=1.1)),
    "punch": (_pose(l_shoulder=1.5, l_elbow=-0.3, r_elbow=1.6), _pose(r_shoulder=1.5, r_elbow=-0.3, l_elbow=1.6)),
    "wave": (_pose(l_shoulder=2.0, l_elbow=1.1, head=0.15), _pose(l_shoulder=2.0, l_elbow=-0.6, head=-0.15)),
    "step": (_pose(root_x=0.18, l_hip=0.35, r_knee=0.55, root_y=0.05), _pose(root_x=-0.18, r_hip=0.35, l_knee=0.55, root_y=0.05)),
    "lock": (_pose(l_shoulder=1.6, r_shoulder=1.6, l_elbow=1.6, r_elbow=1.6, root_y=0.1), _pose(l_shoulder=0.5, r_shoulder=0.5, l_elbow=0.2, r_elbow=0.2)),
    "windmill": (_pose(l_shoulder=2.8, r_shoulder=0.2, torso=0.25), _pose(l_shoulder=0.2, r_shoulder=2.8, torso=-0.25)),
}

GENRE_MOVES: dict[str, tuple[str, ...]] = {
    "BR": ("bounce", "windmill", "kick", "step"),
    "PO": ("punch", "lock", "arm_swing", "bounce"),
    "LO": ("lock", "punch", "kick", "arms_up"),
    "MH": ("bounce", "step", "sway", "arm_swing"),
    "LH": ("wave", "sway", "arms_up", "twist"),
    "HO": ("step", "bounce", "sway", "kick"),
    "WA": ("wave", "punch", "arms_up", "twist"),
    "KR": ("windmill", "kick", "twist", "punch"),
    "JS": ("kick", "step", "bounce", "arm_swing"),
    "JB": ("sway", "twist", "arms_up", "wave"),
}


@dataclass(frozen=True)
class Dancer:
    """One performer: body proportions (torso lengths), looks and camera framing (pixels)."""

    torso: float  # torso length in pixels: the figure's scale, i.e. the camera distance
    head: float
    upper_arm: float
    lower_arm: float
    thigh: float
    shin: float
    shoulder_width: float
    hip_width: float
    limb_width: float
    centre: tuple[float, float]  # rest pelvis position (px)
    skin: tuple[int, int, int]
    hair: tuple[int, int, int]
    shirt: tuple[int, int, int]
    trousers: tuple[int, int, int]
    amplitude: float  # how big this dancer moves, 0.8..1.3
    off_beat_rate: float  # chance that a phrase puts keys on off-beats too
    seed: int


@dataclass(frozen=True)
class SynthDancerConfig:
    """How a choreography is made from beats."""

    phrase_beats: int = 4
    layer_bounce: float = 0.35  # chance a phrase layers a half-size bounce on its move
    timing_jitter_s: float = 0.01  # human timing error around each key


MIN_FIRST_KEY_S = 0.2
SKIN = ((224, 172, 141), (198, 134, 96), (141, 85, 60), (90, 56, 37), (241, 194, 170))


def random_dancer(rng: np.random.Generator, width: int, height: int) -> Dancer:
    """A dancer with random proportions, colours and framing that fits a width x height frame."""
    rel = {  # segment lengths relative to the torso, varied +-12 %
        "head": 0.28, "upper_arm": 0.55, "lower_arm": 0.5, "thigh": 0.72, "shin": 0.68,
        "shoulder_width": 0.55, "hip_width": 0.32, "limb_width": 0.17,
    }  # fmt: skip
    rel = {k: v * rng.uniform(0.88, 1.12) for k, v in rel.items()}
    # Figure height from head top to feet, in torso lengths; camera distance sets its share of the frame.
    figure = 2 * rel["head"] + 1.0 + rel["thigh"] + rel["shin"]
    torso = rng.uniform(0.5, 0.8) * height / figure
    margin_x = (rel["shoulder_width"] / 2 + rel["upper_arm"] + rel["lower_arm"]) * torso * 0.8
    cx = rng.uniform(min(margin_x, width / 2), max(width - margin_x, width / 2))
    feet_gap = height - (rel["thigh"] + rel["shin"]) * torso
    cy = rng.uniform(min(feet_gap, height * 0.55), max(feet_gap * 0.97, height * 0.55))
    colour = lambda: tuple(int(c) for c in rng.integers(20, 236, 3))
    return Dancer(
        torso=torso, centre=(float(cx), float(cy)),
        **{k: v * torso for k, v in rel.items()},
        skin=SKIN[rng.integers(len(SKIN))], hair=tuple(int(c) for c in rng.integers(10, 90, 3)),
        shirt=colour(), trousers=colour(),
        amplitude=float(rng.uniform(0.8, 1.3)), off_beat_rate=float(rng.uniform(0.05, 0.2)),
        seed=int(rng.integers(2**31)),
    )  # fmt: skip


def key_poses(
    beat_times: np.ndarray,
    accents: np.ndarray,
    energy: Callable[[np.ndarray], np.ndarray],
    genre: str,
    dancer: Dancer,
    config: SynthDancerConfig = SynthDancerConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Key times (K,) in seconds and key poses (K, N_POSE): one key per beat, plus off-beat keys
    in the occasional double-time phrase; the first key is REST at t=0."""
    if genre not in GENRE_MOVES:
        raise ValueError(f"unknown genre {genre!r}; choose one of {' '.join(GENRE_MOVES)}")
    beat_times = np.asarray(beat_times, dtype=np.float64)
    if len(beat_times) == 0:
        return np.zeros(1), REST[None].copy()
    rng = np.random.default_rng(dancer.seed)
    loud = np.array([float(energy(t)) for t in beat_times])
    loud = loud / max(loud.max(), 1e-9)
    # Energy dominates (quiet passages barely move), accents add punch.
    gains = dancer.amplitude * (0.3 + 0.7 * loud) * (0.75 + 0.25 * np.asarray(accents, dtype=np.float64))
    vocabulary = GENRE_MOVES[genre]
    times, poses = [0.0], [REST.copy()]
    # The dance starts from REST at t=0; a beat at (or next to) t=0 would be a jump, not a move.
    first = int(np.searchsorted(beat_times, MIN_FIRST_KEY_S))
    # Dancers count from the downbeat: phrases start on beat 0 of the track (a downbeat, as
    # synth_music writes it) and every phrase_beats after, and a move's keys follow the position in
    # the phrase. So the same beat of the bar always gets the same key pose, and which way a dancer
    # moves says where in the bar the music is; a phrase cut by the late start is danced from the middle.
    for start in range(0, len(beat_times), config.phrase_beats):
        move = MOVES[vocabulary[rng.integers(len(vocabulary))]]
        bounce = 0.5 if rng.random() < config.layer_bounce else 0.0
        double_time = rng.random() < dancer.off_beat_rate
        step = 0
        for b in range(start, min(start + config.phrase_beats, len(beat_times))):
            beat_keys = [beat_times[b]]
            if double_time and b + 1 < len(beat_times):
                beat_keys.append((beat_times[b] + beat_times[b + 1]) / 2)
            for t in beat_keys:
                if b >= first:
                    delta = move[step % len(move)] + bounce * MOVES["bounce"][step % 2]
                    times.append(t + rng.normal(0.0, config.timing_jitter_s))
                    poses.append(REST + gains[b] * delta)
                step += 1
    times = np.maximum.accumulate(np.maximum(times, 0.0))
    return times, np.stack(poses)


def interpolate_poses(key_times: np.ndarray, poses: np.ndarray, n_frames: int, fps: float = FPS) -> np.ndarray:
    """(n_frames, N_POSE) poses at frame times, cosine-eased between keys (zero velocity at each
    key), held before the first and after the last key."""
    t = np.arange(n_frames) / fps
    if len(key_times) == 1:
        return np.repeat(poses[:1], n_frames, axis=0)
    seg = np.clip(np.searchsorted(key_times, t, side="right") - 1, 0, len(key_times) - 2)
    span = np.maximum(key_times[seg + 1] - key_times[seg], 1e-9)
    u = np.clip((t - key_times[seg]) / span, 0.0, 1.0)
    ease = (0.5 - 0.5 * np.cos(np.pi * u))[:, None]
    return poses[seg] + ease * (poses[seg + 1] - poses[seg])


def pose_joints(poses: np.ndarray, dancer: Dancer) -> np.ndarray:
    """Forward kinematics: (T, N_POSE) poses -> (T, N_JOINTS, 2) float32 pixel positions (x, y)."""
    p = {name: poses[:, i] for i, name in enumerate(POSE)}
    d = dancer
    pelvis = np.stack([d.centre[0] + p["root_x"] * d.torso, d.centre[1] + p["root_y"] * d.torso], axis=1)
    up = _direction(np.pi + p["torso"])  # angle 0 points down the image
    side = np.stack([-up[:, 1], up[:, 0]], axis=1)  # perpendicular: image right when upright
    neck = pelvis + up * d.torso
    head = neck + _direction(np.pi + p["torso"] + p["head"]) * d.head * 1.2
    joints = np.zeros((len(poses), N_JOINTS, 2))
    joints[:, _J["head"]], joints[:, _J["neck"]], joints[:, _J["pelvis"]] = head, neck, pelvis
    down = p["torso"]
    for prefix, sign in (("l", 1.0), ("r", -1.0)):
        shoulder = neck + side * sign * d.shoulder_width / 2
        upper = down - sign * p[f"{prefix}_shoulder"]
        elbow = shoulder + _direction(upper) * d.upper_arm
        wrist = elbow + _direction(upper - sign * p[f"{prefix}_elbow"]) * d.lower_arm
        hip = pelvis + side * sign * d.hip_width / 2
        thigh = down - sign * p[f"{prefix}_hip"]
        knee = hip + _direction(thigh) * d.thigh
        ankle = knee + _direction(thigh + sign * p[f"{prefix}_knee"]) * d.shin
        for name, value in (("shoulder", shoulder), ("elbow", elbow), ("wrist", wrist), ("hip", hip), ("knee", knee), ("ankle", ankle)):
            joints[:, _J[f"{prefix}_{name}"]] = value
    return joints.astype(np.float32)


def _direction(angle: np.ndarray) -> np.ndarray:
    """Unit vectors (T, 2) at ``angle`` from straight down, counter-clockwise on screen."""
    return np.stack([-np.sin(angle), np.cos(angle)], axis=1)


def background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB: a two-colour gradient with blotchy texture and a floor line."""
    a, b = rng.integers(30, 226, (2, 3)).astype(np.float32)
    angle = rng.uniform(0, np.pi)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    ramp = (np.cos(angle) * xx / width + np.sin(angle) * yy / height)
    ramp = (ramp - ramp.min()) / max(ramp.max() - ramp.min(), 1e-6)
    img = a + ramp[..., None] * (b - a)
    # Texture anchors the flow of the static background at zero instead of letting the dancer's
    # motion spread into a flat region.
    noise = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), rng.uniform(1.0, 3.0))
    img += (noise / max(noise.std(), 1e-6) * rng.uniform(8, 18))[..., None]
    floor = int(height * rng.uniform(0.78, 0.95))
    img[floor:] *= 0.8
    return np.clip(img, 0, 255).astype(np.uint8)


SUBPIXEL_SHIFT = 4
"""Fractional bits of OpenCV drawing coordinates (its ``shift`` argument): 1/16 px, so slow motion
still moves edges smoothly instead of standing still and jumping a pixel."""


def subpixel_points(points: np.ndarray) -> np.ndarray:
    """Pixel coordinates ``(..., 2)`` as OpenCV's fixed-point int32 for ``shift=SUBPIXEL_SHIFT``."""
    return np.round(np.asarray(points) * (1 << SUBPIXEL_SHIFT)).astype(np.int32)


def draw_frame(canvas: np.ndarray, joints: np.ndarray, dancer: Dancer) -> np.ndarray:
    """Draw the figure with joints (N_JOINTS, 2) onto a copy of the RGB canvas (H, W, 3)."""
    img = canvas.copy()
    d = dancer
    thick = max(int(round(d.limb_width)), 1)
    dark = lambda c: tuple(int(v * 0.6) for v in c)

    def limb(a: str, b: str, colour, width: int) -> None:
        p, q = subpixel_points(joints[_J[a]]), subpixel_points(joints[_J[b]])
        cv2.line(img, tuple(p), tuple(q), dark(colour), width + 2, cv2.LINE_AA, SUBPIXEL_SHIFT)
        cv2.line(img, tuple(p), tuple(q), colour, width, cv2.LINE_AA, SUBPIXEL_SHIFT)

    for side in ("l", "r"):
        limb(f"{side}_hip", f"{side}_knee", d.trousers, int(thick * 1.3))
        limb(f"{side}_knee", f"{side}_ankle", d.trousers, thick)
    torso = subpixel_points(joints[[_J["l_shoulder"], _J["r_shoulder"], _J["r_hip"], _J["l_hip"]]])
    cv2.fillConvexPoly(img, torso, d.shirt, cv2.LINE_AA, SUBPIXEL_SHIFT)
    cv2.polylines(img, [torso], True, dark(d.shirt), 1, cv2.LINE_AA, SUBPIXEL_SHIFT)
    for side in ("l", "r"):
        limb(f"{side}_shoulder", f"{side}_elbow", d.shirt, thick)
        limb(f"{side}_elbow", f"{side}_wrist", d.skin, max(int(thick * 0.8), 1))
    head, neck = joints[_J["head"]], joints[_J["neck"]]
    radius = int(round(d.head * (1 << SUBPIXEL_SHIFT)))
    hair_at = head + (head - neck) / max(np.linalg.norm(head - neck), 1e-6) * d.head * 0.25
    cv2.circle(img, tuple(subpixel_points(hair_at)), radius, d.hair, -1, cv2.LINE_AA, SUBPIXEL_SHIFT)
    cv2.circle(img, tuple(subpixel_points(head)), int(radius * 0.9), d.skin, -1, cv2.LINE_AA, SUBPIXEL_SHIFT)
    return img


def render(joints: np.ndarray, dancer: Dancer, width: int, height: int) -> Iterator[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of the dancer at joints (T, N_JOINTS, 2) on its background."""
    canvas = background(np.random.default_rng(dancer.seed + 1), width, height)
    for frame_joints in joints:
        yield draw_frame(canvas, frame_joints, dancer)


def write_video(path: Path, frames: Iterator[np.ndarray], width: int, height: int, fps: float = FPS) -> int:
    """Write RGB frames to an mp4 (MPEG-4 "mp4v"); returns the number of frames written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise OSError(f"OpenCV cannot write {path}")
    n = 0
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            n += 1
    finally:
        writer.release()
    return n


def dance(
    beat_times: np.ndarray,
    accents: np.ndarray,
    energy: Callable[[np.ndarray], np.ndarray],
    genre: str,
    dancer: Dancer,
    n_frames: int,
    config: SynthDancerConfig = SynthDancerConfig(),
) -> np.ndarray:
    """The dancer's joints (n_frames, N_JOINTS, 2) float32 pixels dancing to the given beats."""
    key_times, poses = key_poses(beat_times, accents, energy, genre, dancer, config)
    return pose_joints(interpolate_poses(key_times, poses, n_frames), dancer)
