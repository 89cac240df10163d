"""Contrastive training of the reward model (paper §3.1, §3.3).

    python -m dance.reward.train --data STORE --config small --out runs/small
    python -m dance.reward.train --data STORE --out runs/small --resume      # continue last.pt

Each step draws a batch of aligned pairs (O_t, m[t-w : t+w]) from the store's train split, crops
every flow at random and resizes it to S x S (vectors rescaled), and minimises the symmetric
InfoNCE loss with a learnable temperature; pairs that share a music moment are not each other's
negatives. AdamW with linear warmup then cosine decay; mixed precision on CUDA. Writes
``OUT/last.pt`` (model, optimizer, schedule, step, config, feature version, store manifest hash,
random states), ``OUT/config.json`` and TensorBoard logs in ``OUT/tensorboard``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from dance.music import FEATURE_VERSION, N_CHROMA, N_MFCC
from dance.reward.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from dance.reward.config import ConfigError, RewardConfig, RewardTrainConfig, config_names, load_config
from dance.reward.dataset import DataError, PairSource, open_store
from dance.reward.evaluate import EvalConfig, TorchEncoders, evaluate
from dance.reward.loss import info_nce, same_moment_mask
from dance.reward.model import RewardModel, build_model, describe, music_stats
from dance.reward.preprocess import random_crop_flow

LAST = "last.pt"
# Column groups of the 35-d feature (dance.music): 0 onset envelope, then MFCC, then chroma.
TIMBRE_GROUPS = (slice(1, 1 + N_MFCC), slice(1 + N_MFCC, 1 + N_MFCC + N_CHROMA))


def lr_factor(step: int, train: RewardTrainConfig) -> float:
    """Multiplier of the base learning rate at ``step``: linear warmup, then cosine down to
    ``min_lr_ratio`` at ``train.steps``."""
    if step < train.warmup_steps:
        return (step + 1) / train.warmup_steps
    progress = min(1.0, (step - train.warmup_steps) / max(1, train.steps - train.warmup_steps))
    return train.min_lr_ratio + (1 - train.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def make_optimizer(model: RewardModel, train: RewardTrainConfig) -> torch.optim.AdamW:
    """AdamW; weight decay only on weight matrices and conv kernels (not biases, norms, the
    positional table or the temperature)."""
    decay, no_decay = [], []
    for name, parameter in model.named_parameters():
        (decay if parameter.ndim >= 2 and not name.endswith("position") else no_decay).append(parameter)
    groups = [{"params": decay, "weight_decay": train.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=train.lr)


@dataclass
class TrainBatch:
    """One step's input on the CPU: ``flow (N, 2, S, S)`` cropped and resized, ``music (N, 2w+1, F)``
    windows, ``ignore (N, N)`` bool, the pairs that share a music moment (not each other's negatives)."""

    flow: torch.Tensor
    music: torch.Tensor
    ignore: torch.Tensor


class Trainer:
    """Holds the model, optimizer, schedule and random state of one run; ``step()`` trains on one batch.

    With ``prefetch``, each step draws the next batch on a thread while the model trains on this
    one: the same batches in the same order (one thread draws them all, from the one generator), so
    the same weights bit for bit, and a checkpoint keeps the generator's state from before the batch
    drawn ahead, as if it had not been."""

    def __init__(self, config: RewardConfig, source: PairSource, device: torch.device, model: RewardModel | None = None,
                 prefetch: bool = True) -> None:
        self.config, self.source, self.device = config, source, device
        if model is None:
            model = build_model(config.model)
            model.music_encoder.set_feature_stats(*music_stats([song.features for song in source.music]))
        self.model = model.to(device).train()
        self.optimizer = make_optimizer(self.model, config.train)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda step: lr_factor(step, self.config.train))
        self.amp = device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        self.rng = np.random.default_rng(config.train.seed)
        self.step_count = 0
        self._drawer = ThreadPoolExecutor(1, thread_name_prefix="next-batch") if prefetch else None
        self._ahead: tuple[Future[TrainBatch], dict] | None = None  # the batch drawn ahead, and the generator's state before it

    def step(self) -> float:
        """One optimisation step on a fresh batch; returns the loss."""
        if self._ahead is None:
            batch = self.next_batch()
        else:
            batch, self._ahead = self._ahead[0].result(), None
        if self._drawer is not None and self.step_count + 1 < self.config.train.steps:
            self._ahead = (self._drawer.submit(self.next_batch), copy.deepcopy(self.rng.bit_generator.state))
        return self.update(batch)

    def close(self) -> None:
        """Stop the thread that draws batches ahead (a step after this draws its own)."""
        if self._drawer is not None:
            self._drawer.shutdown(wait=True)
            self._drawer, self._ahead = None, None

    def next_batch(self) -> TrainBatch:
        """Draws the next training batch: pairs, crops, timbre dropout and the same-moment mask."""
        train, m = self.config.train, self.config.model
        batch = self.source.sample(self.rng, train.batch_size, train.times_per_clip, m.window, train.tempo_stretch)
        flow = random_crop_flow(batch.flow, m.input_size, self.rng, train.crop_min, train.crop_max)
        if train.timbre_dropout:
            self._drop_timbre(batch.music)
        ignore = same_moment_mask(torch.from_numpy(batch.music_index), torch.from_numpy(batch.frames), train.same_moment_frames)
        return TrainBatch(flow, torch.from_numpy(batch.music), ignore)

    def update(self, batch: TrainBatch) -> float:
        """One optimisation step on ``batch``; returns the loss."""
        flow = batch.flow.to(self.device)
        music, ignore = batch.music.to(self.device), batch.ignore.to(self.device)
        with torch.autocast(self.device.type, dtype=torch.float16, enabled=self.amp):
            _, z_flow = self.model.encode_flow(flow)
            _, z_music = self.model.encode_music(music)
        loss = info_nce(z_flow, z_music, self.model.temperature_scale(), ignore)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.train.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.step_count += 1
        return float(loss.detach())

    def _drop_timbre(self, music: np.ndarray) -> None:
        """In place on ``music (N, 2w+1, F)``: blanks timbre groups at random (to the training mean)."""
        mean = self.model.music_encoder.feature_mean.cpu().numpy()
        dropped = self.rng.random((len(music), len(TIMBRE_GROUPS))) < self.config.train.timbre_dropout
        for group, columns in enumerate(TIMBRE_GROUPS):
            music[dropped[:, group], :, columns] = mean[columns]

    def state(self) -> dict:
        """Everything besides the model that ``--resume`` restores."""
        state = {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "numpy_rng": self.rng.bit_generator.state if self._ahead is None else self._ahead[1],
            "torch_rng": torch.get_rng_state(),
        }
        if torch.cuda.is_available():
            state["cuda_rng"] = torch.cuda.get_rng_state_all()
        return state

    def restore(self, checkpoint: Checkpoint) -> None:
        """Continues from ``checkpoint`` at its step, with its optimizer, schedule and random states."""
        if self._ahead is not None:
            raise RuntimeError("restore before the first step: a batch was already drawn from the old state")
        state = checkpoint.training
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"].cpu())
        if "cuda_rng" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda_rng"]])
        self.step_count = checkpoint.step

    def checkpoint(self, feature_version: str, manifest_hash: str) -> Checkpoint:
        return Checkpoint(self.config, self.model, self.step_count, feature_version, manifest_hash, self.state())


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {name}: CUDA is not available on this machine")
    return torch.device(name)


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    defaults = RewardTrainConfig()
    parser = argparse.ArgumentParser(
        prog="python -m dance.reward.train",
        description="Train the flow/music reward model contrastively (symmetric InfoNCE) on an extracted store. "
        "Options left out come from the config's train section.",
    )
    parser.add_argument("--data", type=Path, required=True, help="extracted store (python -m dance.data.extract)")
    parser.add_argument(
        "--config",
        default="small",
        help=f"config name ({', '.join(config_names())}) or a YAML path (default: small); ignored with --resume",
    )
    parser.add_argument("--out", type=Path, required=True, help="run folder: last.pt, config.json, tensorboard/")
    parser.add_argument("--steps", type=int, help="total optimisation steps (with --resume: the new total)")
    parser.add_argument("--batch-size", type=int, help="pairs per batch (the InfoNCE negatives are the rest of the batch)")
    parser.add_argument("--lr", type=float, help="peak learning rate of AdamW")
    parser.add_argument("--warmup-steps", type=int, help="linear warmup steps before the cosine decay")
    parser.add_argument("--seed", type=int, help=f"seed of the weights and of the sampling (default from config, {defaults.seed})")
    parser.add_argument(
        "--resume",
        nargs="?",
        const="last",
        metavar="CHECKPOINT",
        help="continue a run at its step with its optimizer state: a checkpoint path, or no value for OUT/last.pt",
    )
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda or cuda:N (default auto)")
    parser.add_argument("--threads", type=int, default=0, help="CPU threads for torch (default 0: torch's choice)")
    parser.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (always one at the end)")
    parser.add_argument("--eval-every", type=int, help="steps between held-out evaluations logged to TensorBoard (0: never)")
    parser.add_argument("--log-every", type=int, help="steps between TensorBoard scalars")
    return parser.parse_args(argv)


def _overrides(args: argparse.Namespace) -> dict:
    return {
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "warmup_steps": args.warmup_steps,
        "seed": args.seed,
        "checkpoint_every": args.checkpoint_every,
        "eval_every": args.eval_every,
        "log_every": args.log_every,
    }


def run(args: argparse.Namespace) -> Path:
    """Trains as ``args`` say; returns the path of the final checkpoint."""
    store = open_store(args.data, FEATURE_VERSION)
    source = PairSource(store, "train")
    held_out = PairSource(store, "test") if store.videos("test") else None
    device = _device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)

    resumed = None
    if args.resume:
        path = args.out / LAST if args.resume == "last" else Path(args.resume)
        resumed = load_checkpoint(path, device)
        if resumed.manifest_hash != store.manifest_hash:
            raise DataError(f"{path} was trained on another store (manifest hash differs from {args.data}'s)")
        if not resumed.training:
            raise CheckpointError(f"{path} has no optimizer state to resume from")
        config = resumed.config.with_train(**_overrides(args))
    else:
        config = load_config(args.config).with_train(**_overrides(args))
        torch.manual_seed(config.train.seed)
    trainer = Trainer(config, source, device, resumed.model if resumed else None)
    if resumed:
        trainer.restore(resumed)

    args.out.mkdir(parents=True, exist_ok=True)
    run_info = {"config": config.to_dict(), "data": str(args.data), "manifest_hash": store.manifest_hash, "feature_version": FEATURE_VERSION}
    (args.out / "config.json").write_text(json.dumps(run_info, indent=2, sort_keys=True))
    train = config.train
    print(f"{config.name}: {describe(trainer.model)}; {len(source.clips)} train clips, device {device}", file=sys.stderr)

    def save() -> Path:
        path = args.out / LAST
        save_checkpoint(path, trainer.checkpoint(FEATURE_VERSION, store.manifest_hash))
        return path

    writer = SummaryWriter(str(args.out / "tensorboard"), purge_step=trainer.step_count)
    bar = tqdm(total=train.steps, initial=trainer.step_count, desc=f"train {config.name}", unit="step", dynamic_ncols=True)
    postfix: dict[str, str] = {}
    started, samples = time.perf_counter(), 0
    try:
        while trainer.step_count < train.steps:
            loss = trainer.step()
            samples += train.batch_size
            step = trainer.step_count
            speed = samples / (time.perf_counter() - started)
            postfix.update(loss=f"{loss:.3f}", samples_s=f"{speed:.1f}")
            if step % train.log_every == 0 or step == train.steps:
                writer.add_scalar("train/loss", loss, step)
                writer.add_scalar("train/lr", trainer.scheduler.get_last_lr()[0], step)
                writer.add_scalar("train/temperature_scale", trainer.model.temperature_scale().item(), step)
                writer.add_scalar("train/samples_per_s", speed, step)
            if held_out and train.eval_every and (step % train.eval_every == 0 or step == train.steps):
                trainer.model.eval()
                metrics = evaluate(TorchEncoders(trainer.model, FEATURE_VERSION, device), held_out, EvalConfig(anchors=train.eval_anchors))
                trainer.model.train()
                writer.add_scalar("heldout/timing_auc", metrics["timing"]["auc"], step)
                if metrics["retrieval"]:
                    writer.add_scalar("heldout/top1", metrics["retrieval"]["top1"], step)
                    postfix["top1"] = f"{metrics['retrieval']['top1']:.2f}"
                postfix["auc"] = f"{metrics['timing']['auc']:.3f}"
            if step % train.checkpoint_every == 0:
                save()
            bar.set_postfix(postfix)
            bar.update(1)
    except KeyboardInterrupt:
        bar.close()
        print(f"interrupted at step {trainer.step_count}; saved {save()} (continue with --resume)", file=sys.stderr)
        raise
    finally:
        trainer.close()
    bar.close()
    writer.close()
    return save()


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    try:
        path = run(args)
    except (ConfigError, DataError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    print(f"wrote {path}; export it with: python -m dance.reward.export --checkpoint {path} --out MODEL_DIR")
    return 0


if __name__ == "__main__":
    sys.exit(main())
