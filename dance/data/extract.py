"""Extract a training store from an AIST-layout folder: ``python -m dance.data.extract``.

Per video: decode at 60 FPS, flow between consecutive frames, resize the flow to the stored
short side (vectors rescaled with it), store float16 (T, 2, H, W) with row 0 zeros. Per song:
the 35-d music features. The manifest is written last, so a store with a manifest is complete.
Every file is written to a temporary name and renamed, so a killed run leaves only whole files,
and a rerun skips the videos that are already done.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from tqdm import tqdm

from dance import usable_cores
from dance.data.aist import AistEntry, AistError, AistWarning, build_index, split_by_music
from dance.data.store import MANIFEST, StoreError, claim_config, remove_partial_files, save_json, save_npy
from dance.flow import FlowBackend, FlowError, get_backend
from dance.music import FEATURE_VERSION, FPS, MusicError, MusicFeatures, music_features

CONFIG_FILE = "extract_config.json"
# Off by more than this, a video is resampled to 60 FPS: each instant takes the frame on screen then.
FPS_TOLERANCE = 0.5


@dataclass(frozen=True)
class ExtractConfig:
    """What ``python -m dance.data.extract`` does; saved as STORE/extract_config.json."""

    corpus: str
    backend: str = "dis"
    dis_preset: str = "medium"
    dis_finest_scale: int | None = None
    raft_model: str = "raft_small"
    raft_weights: str | None = None
    raft_updates: int = 12
    device: str | None = None
    short_side: int = 64
    flow_side: int | None = None  # shrink frames to this short side before the flow (None: as decoded)
    chunk: int = 64  # frame pairs per backend call
    threads: int = 0  # DIS frame pairs of a call computed at once (0: every usable core); the flows are the same
    test_fraction: float = 0.2
    seed: int = 0
    situation: str = "sBM"
    camera: str = "c01"
    strict: bool = False

    def backend_options(self) -> dict:
        if self.backend == "dis":
            if self.dis_finest_scale is None:
                return {"preset": self.dis_preset}
            return {"preset": self.dis_preset, "finest_scale": self.dis_finest_scale}
        return {
            "model": self.raft_model, "weights": self.raft_weights, "device": self.device,
            "num_flow_updates": self.raft_updates,
        }  # fmt: skip


# Settings that change how a run goes, not what it writes: a rerun may change them.
RUN_ONLY_FIELDS = ("chunk", "threads", "device", "strict")


class VideoError(ValueError):
    """A video that cannot be decoded."""


def stored_size(width: int, height: int, short_side: int) -> tuple[int, int]:
    """(width, height) with the shorter side ``short_side`` and the aspect ratio kept."""
    scale = short_side / min(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def resize_flow(flow: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 2, H, W) flow -> (N, 2, height, width), x scaled by width/W and y by height/H."""
    n, _, h, w = flow.shape
    out = np.empty((n, 2, height, width), dtype=np.float32)
    # INTER_AREA averages over the source pixels, so small moving parts are not aliased away.
    interp = cv2.INTER_AREA if width < w else cv2.INTER_LINEAR
    for i in range(n):
        out[i, 0] = cv2.resize(flow[i, 0], (width, height), interpolation=interp) * (width / w)
        out[i, 1] = cv2.resize(flow[i, 1], (width, height), interpolation=interp) * (height / h)
    return out


def read_frames(path: Path, fps: float = FPS) -> Iterator[np.ndarray]:
    """RGB uint8 (H, W, 3) frames of a video at ``fps``; VideoError if it cannot be decoded."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise VideoError(f"{path}: cannot open the video (unreadable or not a video)")
    source_fps = capture.get(cv2.CAP_PROP_FPS) or fps
    step = source_fps / fps
    try:
        index, next_out = 0, 0.0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            if abs(source_fps - fps) <= FPS_TOLERANCE:
                yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            else:
                # Emit this frame for every output instant at which it is on screen (dropping or repeating).
                rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
                while np.floor(next_out + 1e-6) == index:
                    yield rgb
                    next_out += step
            index += 1
    finally:
        capture.release()
    if index == 0:
        raise VideoError(f"{path}: no decodable frames")


def video_flow(
    path: Path, backend: FlowBackend, short_side: int, chunk: int, flow_side: int | None = None
) -> tuple[np.ndarray, tuple[int, int]]:
    """Float16 (T, 2, h, w) flow of a video at the stored size (row 0 zeros) and the source
    (width, height). With ``flow_side``, frames with a longer short side are first shrunk to it,
    so the backend works on (e.g.) 256 px rather than full HD."""
    rows: list[np.ndarray] = []
    previous = None
    batch: list[np.ndarray] = []
    size = source = work = None

    def flush() -> None:
        nonlocal previous
        frames = np.stack(batch)
        pairs_a = np.concatenate([previous[None], frames[:-1]]) if previous is not None else frames[:-1]
        pairs_b = frames if previous is not None else frames[1:]
        if len(pairs_a):
            rows.append(resize_flow(backend.estimate(pairs_a, pairs_b), *size).astype(np.float16))
        previous = frames[-1]
        batch.clear()

    for frame in read_frames(path):
        if source is None:
            source = (frame.shape[1], frame.shape[0])
            size = stored_size(*source, short_side)
            if flow_side is not None and min(source) > flow_side:
                work = stored_size(*source, flow_side)
        elif (frame.shape[1], frame.shape[0]) != source:
            raise VideoError(f"{path}: frame size changes mid-video")
        batch.append(frame if work is None else cv2.resize(frame, work, interpolation=cv2.INTER_AREA))
        if len(batch) == chunk:
            flush()
    if batch:
        flush()
    if source is None or not rows:
        raise VideoError(f"{path}: fewer than two frames")
    w, h = size
    return np.concatenate([np.zeros((1, 2, h, w), np.float16), *rows]), source


def extract(config: ExtractConfig, out: Path, progress: bool = True) -> dict:
    """Build (or finish) the store at ``out`` from ``config.corpus``; returns the manifest."""
    if config.short_side < 8:
        raise StoreError("--short-side must be at least 8 pixels")
    if config.flow_side is not None and config.flow_side < config.short_side:
        raise StoreError("--flow-side must be at least --short-side")
    if config.chunk < 1:
        raise StoreError("--chunk must be >= 1")
    entries = build_index(config.corpus, config.situation, config.camera, config.strict)
    if not entries:
        raise StoreError(f"no {config.situation}/{config.camera} videos with music in {config.corpus}")
    train, test = split_by_music(entries, config.test_fraction, config.seed)
    split = {e.music_id: "train" for e in train} | {e.music_id: "test" for e in test}
    # Threads change how fast, not what: they stay out of backend_options, which the manifest records.
    threads = {"threads": config.threads or usable_cores()} if config.backend == "dis" else {}
    backend = get_backend(config.backend, **config.backend_options(), **threads)
    claim_config(out / CONFIG_FILE, config, RUN_ONLY_FIELDS)
    remove_partial_files(out)

    videos, skipped = [], []
    bar = tqdm(entries, desc="flow", unit="video", disable=not progress)
    for entry in bar:
        bar.set_postfix_str(entry.video_id)
        try:
            videos.append(_video_record(entry, out, backend, config, split[entry.music_id]))
        except VideoError as exc:
            skipped.append({"video_id": entry.video_id, "reason": str(exc)})
            tqdm.write(f"warning: skipping {exc}", file=sys.stderr)

    music = {}
    for music_id in tqdm(sorted({v["music_id"] for v in videos}), desc="music", unit="song", disable=not progress):
        entry = next(e for e in entries if e.music_id == music_id)
        try:
            music[music_id] = _music_record(entry, out, split[music_id])
        except MusicError as exc:
            skipped += [{"video_id": v["video_id"], "reason": str(exc)} for v in videos if v["music_id"] == music_id]
            tqdm.write(f"warning: skipping the videos of {music_id}: {exc}", file=sys.stderr)
    videos = [v for v in videos if v["music_id"] in music]

    manifest = {
        "feature_version": FEATURE_VERSION,
        "backend": config.backend,
        "backend_options": config.backend_options(),
        "fps": FPS,
        "short_side": config.short_side,
        "source": str(Path(config.corpus).resolve()),
        "videos": videos,
        "music": music,
        "skipped": skipped,
    }
    save_json(out / MANIFEST, manifest)
    return manifest


def _video_record(entry: AistEntry, out: Path, backend: FlowBackend, config: ExtractConfig, split: str) -> dict:
    flow_rel, joints_rel = f"flows/{entry.video_id}.npy", f"joints/{entry.video_id}.npy"
    flow_file = out / flow_rel
    flow = _existing(flow_file)
    if flow is None:
        flow, (width, height) = video_flow(entry.video, backend, config.short_side, config.chunk, config.flow_side)
        if entry.joints is not None:
            joints = np.load(entry.joints).astype(np.float32)
            h, w = flow.shape[2:]
            save_npy(out / joints_rel, joints * np.array([w / width, h / height], np.float32))
        # The flow goes last: its presence marks the video done, joints included.
        save_npy(flow_file, flow)
    t, _, h, w = flow.shape
    return {
        "video_id": entry.video_id, "music_id": entry.music_id, "split": split, "frames": int(t),
        "height": int(h), "width": int(w), "flow": flow_rel,
        "joints": joints_rel if entry.joints is not None else None,
    }  # fmt: skip


def _existing(path: Path) -> np.ndarray | None:
    """The finished flow file at ``path`` (memory-mapped), or None when it must be (re)made."""
    if not path.is_file():
        return None
    try:
        flow = np.load(path, mmap_mode="r")
    except (OSError, ValueError):
        return None
    return flow if flow.ndim == 4 and flow.shape[1] == 2 and flow.dtype == np.float16 else None


def _music_record(entry: AistEntry, out: Path, split: str) -> dict:
    rel = f"music/{entry.music_id}.npz"
    path = out / rel
    try:
        features = MusicFeatures.load(path)
    except MusicError:
        features = music_features(entry.music)
        features.save(path)
    return {"path": rel, "split": split, "frames": int(len(features.features)), "bpm": features.bpm}


def main(argv: list[str] | None = None) -> int:
    d = ExtractConfig(corpus="")
    parser = argparse.ArgumentParser(
        prog="python -m dance.data.extract",
        description="Extract optical flow and music features from an AIST-layout folder into a training store.",
    )
    parser.add_argument("--corpus", type=Path, default=Path("demo-out/corpus"), help="AIST-layout folder with videos/ and music/ (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("demo-out/store"), help="store folder to write or finish (default: %(default)s)")
    parser.add_argument("--backend", choices=("dis", "raft"), default=d.backend, help="flow backend (default: %(default)s)")
    parser.add_argument("--preset", choices=("ultrafast", "fast", "medium"), default=d.dis_preset, help="DIS preset (default: %(default)s)")
    parser.add_argument("--dis-finest-scale", type=int, default=None, help="DIS pyramid level to stop at, 0 = full resolution (default: the preset's; 0 follows thin limbs better, ~3x slower)")
    parser.add_argument("--raft-model", choices=("raft_small", "raft_large"), default=d.raft_model, help="RAFT variant (default: %(default)s)")
    parser.add_argument("--raft-weights", default=None, help="RAFT state-dict file, or 'download' for torchvision's pretrained weights (needs internet)")
    parser.add_argument("--raft-updates", type=int, default=d.raft_updates, help="RAFT refinement iterations (default: %(default)s)")
    parser.add_argument("--device", default=None, help="torch device for RAFT (default: cuda if available, else cpu)")
    parser.add_argument("--short-side", type=int, default=d.short_side, help="stored flow's shorter side in pixels (default: %(default)s)")
    parser.add_argument("--flow-side", type=int, default=None, help="compute flow on frames shrunk to this short side (default: the video's own size; e.g. 256 for full-HD AIST videos)")
    parser.add_argument("--chunk", type=int, default=d.chunk, help="frame pairs per flow call (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=d.threads, help="DIS: frame pairs computed at once on this many threads; the flows are the same (default: 0, every usable core)")
    parser.add_argument("--test-fraction", type=float, default=d.test_fraction, help="fraction of music ids held out as test songs (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of the train/test split (default: %(default)s)")
    parser.add_argument("--situation", default=d.situation, help="AIST situation to select (default: %(default)s)")
    parser.add_argument("--camera", default=d.camera, help="AIST camera to select (default: %(default)s)")
    parser.add_argument("--strict", action="store_true", help="fail on malformed names or missing music instead of skipping them")
    args = parser.parse_args(argv)
    usage = [
        f"--test-fraction (test_fraction) must be in [0, 1), got {args.test_fraction}" if not 0 <= args.test_fraction < 1 else "",
        f"--threads must be >= 0 (0: every usable core), got {args.threads}" if args.threads < 0 else "",
        "--backend raft needs weights: give --raft-weights PATH (a state-dict file)" if args.backend == "raft" and not args.raft_weights else "",
    ]
    if any(usage):
        print("error: " + "; ".join(u for u in usage if u), file=sys.stderr)
        return 2
    config = ExtractConfig(
        corpus=str(args.corpus.resolve()), backend=args.backend, dis_preset=args.preset, dis_finest_scale=args.dis_finest_scale, raft_model=args.raft_model,
        raft_weights=args.raft_weights, raft_updates=args.raft_updates, device=args.device,
        short_side=args.short_side, flow_side=args.flow_side, chunk=args.chunk, threads=args.threads, test_fraction=args.test_fraction, seed=args.seed,
        situation=args.situation, camera=args.camera, strict=args.strict,
    )  # fmt: skip
    try:
        with warnings.catch_warnings():
            # Skipped videos are reported as one plain line each, as they happen.
            warnings.simplefilter("always", AistWarning)
            warnings.showwarning = lambda message, *_args, **_kw: tqdm.write(f"warning: {message}", file=sys.stderr)
            manifest = extract(config, args.out)
    except (AistError, StoreError, FlowError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    n_test = sum(v["split"] == "test" for v in manifest["videos"])
    print(
        f"store {args.out}: {len(manifest['videos'])} videos ({n_test} test), {len(manifest['music'])} songs, "
        f"{len(manifest['skipped'])} skipped"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
