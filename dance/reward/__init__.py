"""The reward model: flow and music encoders trained contrastively (paper §3.1).

Public API (see docs/internals.md for the contracts):
  load_config(name_or_path) -> RewardConfig            named configs: "paper", "small"
  build_model(model_config) -> RewardModel              .encode_flow / .encode_music -> (h, z)
  load_checkpoint(path) -> Checkpoint                   .model, .config, .step, .feature_version
  export_onnx(model, config, out_dir, provenance)       flow_encoder.onnx, music_encoder.onnx
  music_windows(features, frames, w), prepare_flow(flow, size)
  OnnxEncoders(model_dir)                               the exported pair in onnxruntime (dance.reward.runtime)

Names resolve on first use, so ``python -m dance.reward.<tool>`` does not import its own module
twice and ``import dance.reward.windows`` stays light.
"""

from importlib import import_module

_HOMES = {
    "Checkpoint": "checkpoint",
    "CheckpointError": "checkpoint",
    "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint",
    "ConfigError": "config",
    "ModelConfig": "config",
    "RewardConfig": "config",
    "RewardTrainConfig": "config",
    "load_config": "config",
    "ExportError": "export",
    "Provenance": "export",
    "export_onnx": "export",
    "RewardModel": "model",
    "build_model": "model",
    "prepare_flow": "preprocess",
    "ModelError": "runtime",
    "OnnxEncoders": "runtime",
    "music_windows": "windows",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module 'dance.reward' has no attribute {name!r}")
    return getattr(import_module(f"dance.reward.{_HOMES[name]}"), name)
