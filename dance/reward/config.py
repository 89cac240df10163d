"""Configuration of the reward model and its training, and the loader for named configs.

A config is a YAML file with two sections, ``model`` and ``train``; the named ones live in
``dance/reward/configs/<name>.yaml``. The dataclasses below are the single source of defaults;
YAML only overrides fields, and unknown fields are an error (a typo must not go unnoticed).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

CONFIG_DIR = Path(__file__).parent / "configs"
MUSIC_NORMS = ("dataset", "window")


class ConfigError(ValueError):
    """A config name, file or field that cannot be used; the message says which and why."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of both encoders and their heads.

    ``flow_encoder`` is ``"resnet50"``, ``"resnet18"`` (torchvision, weights=None, 2-channel first
    conv) or ``"cnn"`` (a compact conv net, ``cnn_channels`` per stride-2 stage).
    """

    flow_encoder: str = "resnet50"
    input_size: int = 224
    # Flow enters the graph in pixels per frame at S x S; dividing by S makes it a fraction of the
    # frame per frame (resolution independent) and the gain brings dancer-sized motion to O(1).
    flow_gain: float = 100.0
    cnn_channels: tuple[int, ...] = (32, 64, 128, 256)
    window: int = 60
    # Frames per music token: the window's 2w+1 frames are cut into patches of this many frames,
    # each embedded by one linear map (which sees every frame of its patch, so no timing is lost);
    # the patch holding frame t is the centre token. 1 = a token per frame, as in the paper.
    music_patch: int = 1
    n_features: int = 35
    # How music windows are normalised before E_m. "dataset": every column by the training set's
    # mean and std (the paper's recipe). "window": each signal column (onset strength, MFCC, chroma)
    # also by its own mean and spread within the window, so a song's level and timbre, which
    # recorded mixes do not share with the synthetic training songs, drop out and the way the
    # features move within the window (onsets, changes) remains.
    music_norm: str = "dataset"
    d_model: int = 512
    n_layers: int = 4
    n_heads: int = 8
    ff_dim: int = 2048
    dropout: float = 0.1
    embed_dim: int = 512
    head_hidden: int = 512
    logit_scale_init: float = 2.659  # log(1 / 0.07), CLIP's starting temperature
    logit_scale_max: float = 4.6052  # log(100): caps the learnable temperature

    def __post_init__(self) -> None:
        if self.flow_encoder not in ("resnet50", "resnet18", "cnn"):
            raise ConfigError(f"model.flow_encoder must be resnet50, resnet18 or cnn, not {self.flow_encoder!r}")
        if self.music_norm not in MUSIC_NORMS:
            raise ConfigError(f"model.music_norm must be one of {', '.join(MUSIC_NORMS)}, not {self.music_norm!r}")
        if self.d_model % self.n_heads:
            raise ConfigError(f"model.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.window < 0 or self.input_size < 16:
            raise ConfigError("model.window must be >= 0 and model.input_size >= 16")
        if self.music_patch < 1 or self.music_patch % 2 == 0 or (2 * self.window + 1) % self.music_patch:
            raise ConfigError(
                f"model.music_patch ({self.music_patch}) must be odd and divide the window length 2w+1 = {2 * self.window + 1}"
            )
        object.__setattr__(self, "cnn_channels", tuple(int(c) for c in self.cnn_channels))


@dataclass(frozen=True)
class RewardTrainConfig:
    """Optimisation and sampling for ``python -m dance.reward.train``."""

    steps: int = 20000
    batch_size: int = 128
    lr: float = 3e-4
    weight_decay: float = 0.05
    warmup_steps: int = 500
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    # Random crop keeps this fraction range of each side before the resize back to S x S.
    crop_min: float = 0.7
    crop_max: float = 1.0
    # Each clip of a batch is played at a rate drawn log-uniformly in 1/tempo_stretch ..
    # tempo_stretch (music resampled in time, flow scaled): more tempos than the corpus has.
    tempo_stretch: float = 1.0
    # Each batch holds batch_size / times_per_clip clips at this many frames each (all frames of
    # one clip when the batch is smaller), so negatives come from other clips and from other
    # times of the same clip.
    times_per_clip: int = 4
    # Per sample, each timbre group of the music features (MFCC, chroma) is replaced by its
    # training mean with this probability: with few songs the timbre alone names the song, and the
    # model would learn song identity instead of the rhythm that carries over to new music.
    timbre_dropout: float = 0.0
    # Two samples of the same music closer than this many frames show the same music moment, so
    # neither is used as a negative for the other.
    same_moment_frames: int = 3
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    # Held-out metrics logged to TensorBoard every this many steps (0: never), on this many anchors.
    eval_every: int = 500
    eval_anchors: int = 300

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 2:
            raise ConfigError("train.steps must be >= 1 and train.batch_size >= 2")
        if self.times_per_clip < 1:
            raise ConfigError("train.times_per_clip must be >= 1")
        if not 0.0 < self.crop_min <= self.crop_max <= 1.0:
            raise ConfigError("train.crop_min/crop_max must satisfy 0 < crop_min <= crop_max <= 1")
        if not self.tempo_stretch >= 1.0:
            raise ConfigError("train.tempo_stretch must be >= 1 (1: no stretching)")


@dataclass(frozen=True)
class RewardConfig:
    """A named pair of model and training configs."""

    name: str
    model: ModelConfig = field(default_factory=ModelConfig)
    train: RewardTrainConfig = field(default_factory=RewardTrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def with_train(self, **overrides: Any) -> RewardConfig:
        """A copy with some training fields replaced (``None`` values are ignored)."""
        changes = {k: v for k, v in overrides.items() if v is not None}
        return dataclasses.replace(self, train=dataclasses.replace(self.train, **changes))

    @classmethod
    def from_dict(cls, data: dict[str, Any], name: str | None = None) -> RewardConfig:
        """Builds a config from a dict shaped like ``to_dict`` (the YAML files are a subset)."""
        if not isinstance(data, dict):
            raise ConfigError("a reward config must be a mapping with 'model' and 'train' sections")
        unknown = set(data) - {"name", "model", "train"}
        if unknown:
            raise ConfigError(f"unknown config sections: {sorted(unknown)}")
        return cls(
            name=str(data.get("name") or name or "custom"),
            model=_build(ModelConfig, data.get("model") or {}, "model"),
            train=_build(RewardTrainConfig, data.get("train") or {}, "train"),
        )


def _build(kind: type, values: dict[str, Any], section: str) -> Any:
    if not isinstance(values, dict):
        raise ConfigError(f"config section {section!r} must be a mapping")
    known = {f.name for f in dataclasses.fields(kind)}
    unknown = set(values) - known
    if unknown:
        raise ConfigError(f"unknown {section} fields: {sorted(unknown)} (known: {sorted(known)})")
    try:
        return kind(**values)
    except TypeError as error:
        raise ConfigError(f"bad {section} config: {error}") from None


def config_names() -> list[str]:
    """Names of the configs shipped in ``dance/reward/configs``."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def load_config(name_or_path: str | Path) -> RewardConfig:
    """Loads a named config (``"paper"``, ``"small"``) or a YAML/JSON file path."""
    text = str(name_or_path)
    path = Path(text)
    if not path.suffix and not path.exists():
        path = CONFIG_DIR / f"{text}.yaml"
        if not path.exists():
            raise ConfigError(f"no config named {text!r}; known names: {', '.join(config_names())}")
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"config file {path} is not valid YAML: {error}") from None
    return RewardConfig.from_dict(data or {}, name=path.stem)
