"""The reward model: flow and music encoders trained contrastively (paper §3.1).

Public API (see docs/internals.md for the contracts):
  load_config(name_or_path) -> RewardConfig            named configs: "paper", "small"
  build_model(model_config) -> RewardModel              .encode_flow / .encode_music -> (h, z)
  load_checkpoint(path) -> Checkpoint                   .model, .config, .step, .feature_version
  export_onnx(model, config, out_dir, provenance)       flow_encoder.onnx, music_encoder.onnx
  music_windows(features, frames, w), prepare_flow(flow, size)
"""

from dance.reward.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from dance.reward.config import ConfigError, ModelConfig, RewardConfig, TrainConfig, load_config
from dance.reward.export import ExportError, Provenance, export_onnx
from dance.reward.model import RewardModel, build_model
from dance.reward.preprocess import prepare_flow
from dance.reward.windows import music_windows

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "ConfigError",
    "ExportError",
    "ModelConfig",
    "Provenance",
    "RewardConfig",
    "RewardModel",
    "TrainConfig",
    "build_model",
    "export_onnx",
    "load_checkpoint",
    "load_config",
    "music_windows",
    "prepare_flow",
    "save_checkpoint",
]
