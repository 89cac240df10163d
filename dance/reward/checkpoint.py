"""Training checkpoints: the model with its config, the data it was trained on, and everything
``--resume`` needs to continue at the same step (optimizer, schedule, random generators)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from dance.reward.config import ConfigError, RewardConfig
from dance.reward.model import RewardModel, build_model


class CheckpointError(ValueError):
    """A checkpoint file that is missing or not one of ours."""


@dataclass
class Checkpoint:
    """What a checkpoint holds. ``training`` has the optimizer, scheduler and RNG states
    (empty for a checkpoint that only carries a model)."""

    config: RewardConfig
    model: RewardModel
    step: int
    feature_version: str
    manifest_hash: str | None
    training: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(path: str | Path, checkpoint: Checkpoint) -> None:
    """Writes ``checkpoint`` to ``path`` atomically (a killed run never leaves half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": "flowdance-reward-checkpoint-v1",
        "config": checkpoint.config.to_dict(),
        "model": checkpoint.model.state_dict(),
        "step": checkpoint.step,
        "feature_version": checkpoint.feature_version,
        "manifest_hash": checkpoint.manifest_hash,
        "training": checkpoint.training,
    }
    partial = path.with_name(f".{path.name}.partial")
    torch.save(payload, partial)
    partial.replace(path)


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> Checkpoint:
    """Reads a checkpoint written by :func:`save_checkpoint`; the model is in eval mode on ``device``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:  # torch raises many kinds for a file that is not a checkpoint
        raise CheckpointError(f"{path} is not a readable checkpoint: {error}") from None
    if not isinstance(payload, dict) or payload.get("format") != "flowdance-reward-checkpoint-v1":
        raise CheckpointError(f"{path} is not a flowdance reward-model checkpoint")
    try:
        config = RewardConfig.from_dict(payload["config"])
    except ConfigError as error:
        raise CheckpointError(f"{path} holds an unusable config: {error}") from None
    model = build_model(config.model)
    model.load_state_dict(payload["model"])
    model.to(device).eval()
    return Checkpoint(
        config=config,
        model=model,
        step=int(payload["step"]),
        feature_version=str(payload["feature_version"]),
        manifest_hash=payload["manifest_hash"],
        training=payload["training"],
    )
