"""Held-out evaluation of a reward model: retrieval, timing AUC, aligned vs mismatched similarity.

    python -m dance.reward.evaluate --data STORE --checkpoint runs/small/last.pt --out eval/
    python -m dance.reward.evaluate --data STORE --model-dir models/small --out eval/

On the test songs (the store's split is by music id, so none was seen in training), for anchors
(clip, frame t) drawn at random:
  (a) retrieval: the flow O_t ranks its true window m_t among K = 16 candidates (1 true + 15 windows
      of other test songs at random times); top-1 and top-5 accuracy, with chance 1/K and 5/K;
  (b) timing: the fraction of (anchor, shift) pairs with sim(O_t, m_t) > sim(O_t, m_{t+d}) (ties
      count half; this is the AUC of the paired comparison) for shifts d within the same song (beat
      length from the song's tempo): the headline draws one |d| per anchor uniformly from half a
      beat to ``max_beats`` beats, with a random sign; the breakdown uses exact multiples of half a
      beat (whole-beat shifts land on the same beat phase and are the hardest);
  (c) mean cosine similarity of aligned, time-shifted and other-song pairs.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from tqdm import tqdm

from dance.reward.checkpoint import CheckpointError, load_checkpoint
from dance.reward.dataset import DataError, PairSource, open_store
from dance.reward.model import RewardModel
from dance.reward.preprocess import prepare_flow
from dance.reward.runtime import ModelError, OnnxEncoders

CHUNK = 256


class Encoders(Protocol):
    """Anything that maps prepared flows and raw windows to their ``z`` embeddings."""

    window: int
    input_size: int
    feature_version: str

    def flow_z(self, flow: np.ndarray) -> np.ndarray:
        """``(N, 2, S, S)`` prepared flow -> ``(N, D)``."""

    def music_z(self, music: np.ndarray) -> np.ndarray:
        """``(N, 2w+1, F)`` raw windows -> ``(N, D)``."""


class TorchEncoders:
    """A reward model in torch (a checkpoint, or the model being trained)."""

    def __init__(self, model: RewardModel, feature_version: str, device: str | torch.device = "cpu") -> None:
        self.model, self.device, self.feature_version = model, torch.device(device), feature_version
        self.window, self.input_size = model.config.window, model.config.input_size

    @torch.no_grad()
    def flow_z(self, flow: np.ndarray) -> np.ndarray:
        return self.model.encode_flow(torch.from_numpy(flow).to(self.device))[1].float().cpu().numpy()

    @torch.no_grad()
    def music_z(self, music: np.ndarray) -> np.ndarray:
        return self.model.encode_music(torch.from_numpy(music).to(self.device))[1].float().cpu().numpy()


@dataclass(frozen=True)
class EvalConfig:
    """What ``evaluate`` samples; saved beside its results."""

    anchors: int = 1000
    candidates: int = 16
    max_beats: float = 2.0
    seed: int = 0


def _unit(z: np.ndarray) -> np.ndarray:
    return z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)


def _embed(function, inputs: np.ndarray) -> np.ndarray:
    return _unit(np.concatenate([function(inputs[i : i + CHUNK]) for i in range(0, len(inputs), CHUNK)]))


def paired_auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Fraction of pairs with ``positive[i] > negative[i]`` (ties count half); inputs ``(N,)``."""
    return float(np.mean((positive > negative) + 0.5 * (positive == negative)))


def _shifts(source: PairSource, clips: np.ndarray, frames: np.ndarray, beats: np.ndarray, rng: np.random.Generator):
    """Frames t +- ``beats (N,)`` beats, the sign flipped where needed to stay inside the clip;
    returns (shifted frames, usable mask). Songs without a tempo (bpm 0) are not usable."""
    songs = [source.music[source.clips[c].music_index] for c in clips]
    bpm = np.array([song.bpm for song in songs])
    beat = np.array([60.0 * song.fps for song in songs]) / np.where(bpm > 0, bpm, 1.0)
    offset = np.maximum(1, np.round(beats * beat)).astype(np.int64)
    length = np.array([source.clips[c].frames for c in clips])
    sign = np.where(rng.random(len(frames)) < 0.5, -1, 1)
    shifted = frames + sign * offset
    flipped = frames - sign * offset
    outside = (shifted < 1) | (shifted >= length)
    shifted = np.where(outside, flipped, shifted)
    return shifted, (shifted >= 1) & (shifted < length) & (bpm > 0)


def evaluate(encoders: Encoders, source: PairSource, config: EvalConfig, progress: bool = False) -> dict:
    """The metrics of the module docstring on ``source`` (a held-out split), as a JSON-able dict."""
    rng = np.random.default_rng(config.seed)
    w = encoders.window
    clips = source.random_clips(rng, config.anchors)
    frames = source.random_frames(rng, clips)
    batch = source.pairs(clips, frames, w)
    half_beats = range(1, int(2 * config.max_beats) + 1)
    bar = tqdm(total=4 + len(half_beats), desc="evaluate", disable=not progress, leave=False)
    z_flow = _embed(encoders.flow_z, prepare_flow(batch.flow, encoders.input_size))
    z_true = _embed(encoders.music_z, batch.music)
    aligned = np.sum(z_flow * z_true, axis=1)
    bar.update(2)

    results: dict = {"anchors": int(config.anchors), "songs": len(source.music_ids), "clips": len(source.clips)}

    def shifted_similarity(beats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shifted, usable = _shifts(source, clips, frames, beats, rng)
        z_shift = _embed(encoders.music_z, source.window_batch(batch.music_index[usable], shifted[usable], w))
        bar.update(1)
        return np.sum(z_flow[usable] * z_shift, axis=1), usable

    negative, usable = shifted_similarity(rng.uniform(0.5, config.max_beats, size=len(clips)))
    by_shift = {}
    for k in half_beats:
        exact, exact_usable = shifted_similarity(np.full(len(clips), k / 2))
        by_shift[f"{k / 2:g} beat"] = {"auc": paired_auc(aligned[exact_usable], exact), "pairs": int(exact_usable.sum())}
    results["timing"] = {
        "auc": paired_auc(aligned[usable], negative),
        "pairs": int(usable.sum()),
        "shifts_beats": [0.5, config.max_beats],
        "by_shift": by_shift,
    }
    results["similarity"] = {"aligned": float(aligned.mean()), "shifted": float(negative.mean())}

    if len(source.music_ids) >= 2:
        others = config.candidates - 1
        other_song = np.empty((len(clips), others), dtype=np.int64)
        for i, song in enumerate(batch.music_index):
            choices = np.delete(np.arange(len(source.music_ids)), song)
            other_song[i] = rng.choice(choices, size=others)
        song_lengths = np.array([len(m.features) for m in source.music])
        other_frames = rng.integers(1, song_lengths[other_song])
        z_other = _embed(encoders.music_z, source.window_batch(other_song.ravel(), other_frames.ravel(), w))
        other = np.einsum("nd,nkd->nk", z_flow, z_other.reshape(len(clips), others, -1))
        rank = np.sum(other >= aligned[:, None], axis=1)  # ties rank against the true window
        results["retrieval"] = {
            "candidates": config.candidates,
            "top1": float(np.mean(rank < 1)),
            "top5": float(np.mean(rank < 5)),
            "chance_top1": 1.0 / config.candidates,
            "chance_top5": min(5, config.candidates) / config.candidates,
        }
        results["similarity"]["other_song"] = float(other.mean())
    else:
        results["retrieval"] = None  # one held-out song: no other songs to rank against
    bar.update(1)
    bar.close()
    return results


def markdown(results: dict) -> str:
    """A short markdown table of ``evaluate``'s results."""
    lines = ["| metric | value |", "| --- | --- |"]
    retrieval = results["retrieval"]
    if retrieval:
        lines += [
            f"| top-1 among {retrieval['candidates']} | {retrieval['top1']:.3f} (chance {retrieval['chance_top1']:.3f}, "
            f"{retrieval['top1'] / retrieval['chance_top1']:.1f}x) |",
            f"| top-5 among {retrieval['candidates']} | {retrieval['top5']:.3f} (chance {retrieval['chance_top5']:.3f}) |",
        ]
    else:
        lines.append("| retrieval | n/a (a single held-out song) |")
    low, high = results["timing"]["shifts_beats"]
    lines.append(f"| timing AUC, shifts uniform in {low:g}-{high:g} beats | {results['timing']['auc']:.3f} |")
    for shift, entry in results["timing"]["by_shift"].items():
        lines.append(f"| timing AUC, shift {shift} | {entry['auc']:.3f} |")
    similarity = results["similarity"]
    lines.append(f"| mean cos, aligned | {similarity['aligned']:.3f} |")
    lines.append(f"| mean cos, same song shifted | {similarity['shifted']:.3f} |")
    if "other_song" in similarity:
        lines.append(f"| mean cos, other song | {similarity['other_song']:.3f} |")
    header = (
        f"Evaluation on the {results['split']} split: {results['songs']} songs, {results['clips']} clips, {results['anchors']} anchors "
        f"(model: {results['model']})\n\n"
    )
    return header + "\n".join(lines) + "\n"


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m dance.reward.evaluate",
        description="Evaluate a reward model on the held-out songs of a store: retrieval among K candidates, "
        "timing AUC against shifts of half a beat and more, and mean similarities. Writes metrics.json and metrics.md.",
    )
    parser.add_argument("--data", type=Path, required=True, help="extracted store (python -m dance.data.extract)")
    model = parser.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", type=Path, help="a training checkpoint (runs the torch model)")
    model.add_argument("--model-dir", type=Path, help="an exported model folder (runs the ONNX files with onnxruntime)")
    parser.add_argument("--out", type=Path, required=True, help="folder for metrics.json, metrics.md and eval_config.json")
    parser.add_argument("--split", default="test", choices=["test", "train"], help="split to evaluate (default: test)")
    parser.add_argument("--anchors", type=int, default=EvalConfig.anchors, help=f"random (clip, frame) anchors (default {EvalConfig.anchors})")
    parser.add_argument("--candidates", type=int, default=EvalConfig.candidates, help=f"K for retrieval (default {EvalConfig.candidates})")
    parser.add_argument("--max-beats", type=float, default=EvalConfig.max_beats, help=f"timing shifts run from half a beat to this many beats (default {EvalConfig.max_beats:g})")
    parser.add_argument("--seed", type=int, default=EvalConfig.seed, help=f"sampling seed (default {EvalConfig.seed})")
    args = parser.parse_args(argv)
    if args.anchors < 1 or args.candidates < 2 or args.max_beats < 0.5:
        parser.error("--anchors must be >= 1, --candidates >= 2 and --max-beats >= 0.5")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    config = EvalConfig(anchors=args.anchors, candidates=args.candidates, max_beats=args.max_beats, seed=args.seed)
    try:
        if args.checkpoint:
            checkpoint = load_checkpoint(args.checkpoint)
            encoders: Encoders = TorchEncoders(checkpoint.model, checkpoint.feature_version)
            name = str(args.checkpoint)
        else:
            encoders = OnnxEncoders(args.model_dir, device="cpu")
            name = str(args.model_dir)
        source = PairSource(open_store(args.data, encoders.feature_version), args.split)
        results = evaluate(encoders, source, config, progress=True)
    except (CheckpointError, DataError, ModelError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    results.update(model=name, data=str(args.data), split=args.split, config=asdict(config))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "metrics.json").write_text(json.dumps(results, indent=2))
    (args.out / "eval_config.json").write_text(json.dumps(asdict(config), indent=2))
    table = markdown(results)
    (args.out / "metrics.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
