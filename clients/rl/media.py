"""Media of a performance: the video with its song, side-by-side videos, the speed plot (paper
Fig. 4), and songs cut to the seconds that are danced. ffmpeg is imageio-ffmpeg's binary."""

from __future__ import annotations

import dataclasses
import re
import subprocess
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import soundfile as sf

from clients.rl.rollouts import Performance
from dance.music import read_audio


class MediaError(RuntimeError):
    """ffmpeg could not write a file; the message has the end of its report."""


def write_video(performance: Performance, path: str | Path) -> Path:
    """H.264 MP4 of the frames at 60 FPS with the song muxed in as AAC (imageio-ffmpeg's binary).

    The file lasts exactly as long as the frames: a longer song is cut, and a song shorter by
    the last partial music frame does not cost the last video frame (as ``-shortest`` would).
    """
    import imageio_ffmpeg

    path = Path(path)
    frames = even_sized(performance.frames)
    height, width = frames.shape[1:3]
    writer = imageio_ffmpeg.write_frames(
        str(path), (width, height), fps=performance.fps, audio_path=str(performance.audio), audio_codec="aac",
        macro_block_size=1, output_params=["-t", f"{len(frames) / performance.fps:.4f}"], ffmpeg_log_level="error",
    )
    try:
        writer.send(None)
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
    except OSError as exc:  # ffmpeg quit: its report is in the message
        raise MediaError(f"ffmpeg could not write {path}: {str(exc)[-600:]}") from exc
    if "Video" not in media_streams(path):
        raise MediaError(f"ffmpeg wrote no video stream to {path}")
    return path


def even_sized(frames: np.ndarray) -> np.ndarray:
    """``frames`` (T, H, W, 3), with the last row and/or column repeated where H or W is odd:
    H.264 in yuv420p, what players expect, needs even sides."""
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if not (pad_h or pad_w):
        return frames
    return np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")


GIF_FPS = 20
"""A GIF's frame delays are in hundredths of a second and browsers slow any under 2 to 10: every
third frame of the 60 FPS dance (5 each) keeps its pace, and a beat's mark (`BEAT_MARK_FRAMES`)
still shows on two frames."""


def write_gif(performance: Performance, path: str | Path, start: float = 0.0, seconds: float = 5.0) -> Path:
    """A looping GIF of ``seconds`` of the frames from ``start`` (s) at `GIF_FPS`, no sound; for
    pages that show a dance inline (the README)."""
    import imageio.v3 as iio

    step = max(1, round(performance.fps / GIF_FPS))
    first = int(round(start * performance.fps))
    frames = performance.frames[first : first + int(round(seconds * performance.fps)) : step]
    if not len(frames):
        raise MediaError(f"no frames to write to {path}: the dance lasts {len(performance.frames) / performance.fps:.1f} s, the GIF starts at {start:g} s")
    iio.imwrite(path, np.ascontiguousarray(frames), extension=".gif", plugin="pillow", duration=1000 * step / performance.fps, loop=0)
    return Path(path)


def media_streams(path: str | Path) -> list[str]:
    """Stream kinds (``"Video"``, ``"Audio"``) in a media file, read from ``ffmpeg -i``'s report."""
    import imageio_ffmpeg

    report = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True, text=True).stderr
    return re.findall(r"Stream #\d+:\d+.*?: (Video|Audio):", report)


def plot_speed(performance: Performance, path: str | Path, title: str = "") -> Path:
    """Fig. 4: kinematic speed (grey), kinematic beats (dashed grey) and music beats (red) over
    time, and the reward similarity of each step (green, right axis)."""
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
    handles, labels = ax.get_legend_handles_labels()
    if len(performance.similarity):
        # The reward each step earned, on its own scale: where the dance fits the music and where not.
        twin = ax.twinx()
        (line,) = twin.plot(seconds[1 : len(performance.similarity) + 1], performance.similarity, color=SIMILARITY_PLOT_COLOUR, linewidth=0.9, alpha=0.8)
        twin.set_ylabel("reward similarity")
        twin.set_ylim(-1, 1)
        handles, labels = [*handles, line], [*labels, "reward similarity"]
    ax.legend(handles, labels, loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


VIDEO_LABEL_SCALE = 0.4
SIMILARITY_PLOT_COLOUR = "tab:green"


def cut_song(audio: Path, out: Path, max_seconds: float) -> Path:
    """``audio``'s first ``max_seconds`` as a mono 16-bit wav in ``out`` (kept from an earlier run)."""
    path = out / f"{audio.stem}.wav"
    if not path.is_file():
        samples, rate = read_audio(audio, max_seconds=max_seconds)
        out.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp.wav")
        sf.write(str(tmp), samples, rate, subtype="PCM_16")
        tmp.replace(path)
    return path


def labelled(performance: Performance, label: str) -> Performance:
    """The performance with ``label`` written in the top-left corner of every frame."""
    frames = performance.frames.copy()
    thickness = max(1, frames.shape[2] // 256)
    scale = VIDEO_LABEL_SCALE * frames.shape[2] / 128
    for frame in frames:
        cv2.putText(frame, label, (3, int(14 * frames.shape[2] / 128)), cv2.FONT_HERSHEY_SIMPLEX, scale, (200, 30, 30), thickness, cv2.LINE_AA)
    return dataclasses.replace(performance, frames=frames)


# A beat's mark stays on for a tenth of a second (6 frames at 60 FPS), long enough to see.
BEAT_MARK_FRAMES = 6
MUSIC_BEAT_COLOUR = (230, 40, 40)
KINEMATIC_BEAT_COLOUR = (240, 240, 240)
SIMILARITY_COLOUR = (40, 200, 80)


def marked(performance: Performance) -> Performance:
    """The performance with what the metrics compare drawn on every frame: a red square (top right)
    for `BEAT_MARK_FRAMES` frames from each music beat, a white square left of it from each
    kinematic beat, and along the bottom a green bar as long as the frame's reward similarity
    ``s`` says, ``(s + 1) / 2`` of the width (the first frame, with no pair yet, has none)."""
    frames = performance.frames.copy()
    t, height, width = frames.shape[:3]
    side = max(2, min(height, width) // 10)
    bar = max(1, height // 32)
    marks = ((performance.music.beats, width, MUSIC_BEAT_COLOUR), (performance.kinematic_beats(), width - side - 1, KINEMATIC_BEAT_COLOUR))
    for beats, right, colour in marks:
        for beat in np.asarray(beats, dtype=np.int64):
            frames[max(beat, 0) : beat + BEAT_MARK_FRAMES, :side, right - side : right] = colour
    lengths = np.round((np.clip(performance.similarity, -1.0, 1.0) + 1.0) / 2.0 * width).astype(np.int64)
    for i, length in enumerate(lengths[: t - 1], start=1):
        frames[i, height - bar :, :length] = SIMILARITY_COLOUR
    return dataclasses.replace(performance, frames=frames)


def hstack_videos(parts: Sequence[Path], audio: Path, out: Path) -> Path:
    """Videos of equal height side by side, with ``audio`` muxed in, as H.264 + AAC MP4 (imageio-ffmpeg);
    Debian's Chromium plays it in a web page (tests/clients/rl/test_evaluate.py)."""
    import imageio_ffmpeg

    inputs = [arg for part in parts for arg in ("-i", str(part))]
    streams = "".join(f"[{i}:v]" for i in range(len(parts)))
    graph = f"{streams}hstack=inputs={len(parts)}[v]" if len(parts) > 1 else "[0:v]null[v]"
    command = [
        imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", *inputs, "-i", str(audio),
        "-filter_complex", graph, "-map", "[v]", "-map", f"{len(parts)}:a", "-c:v", "libx264", "-pix_fmt", "yuv420p",
        # faststart: the index up front, so a browser (evaluate's index.html) plays it before the whole file is in.
        "-c:a", "aac", "-shortest", "-movflags", "+faststart", str(out),
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise MediaError(f"ffmpeg could not write {out}: {result.stderr.strip()[-500:]}")
    return out
