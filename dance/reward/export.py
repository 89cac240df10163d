"""Export of the two encoders to ONNX, with metadata and an onnxruntime parity check.

    python -m dance.reward.export --checkpoint runs/small/last.pt --out models/small
    python -m dance.reward.export --config small --untrained --out models/untrained

writes ``flow_encoder.onnx`` (``flow`` -> ``h``, ``z``), ``music_encoder.onnx`` (``music`` ->
``h``, ``z``) and ``config.json`` into the model folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from dance.music import FEATURE_VERSION
from dance.reward.checkpoint import CheckpointError, load_checkpoint
from dance.reward.config import ConfigError, RewardConfig, config_names, load_config
from dance.reward.model import RewardModel, build_model
from dance.reward.runtime import FLOW_FILE, MUSIC_FILE

CONFIG_FILE = "config.json"
OPSET = 17
PARITY_BATCHES = (1, 3, 16)
PARITY_TOLERANCE = 1e-4


class ExportError(RuntimeError):
    """The export failed or its ONNX files do not reproduce the torch model."""


@dataclass(frozen=True)
class Provenance:
    """Where the exported weights came from; written into the metadata and ``config.json``."""

    trained: bool
    feature_version: str
    step: int = 0
    manifest_hash: str | None = None
    checkpoint: str | None = None


class _EncoderGraph(nn.Module):
    """One side of the model as a graph of its own: ``side`` is ``"flow"`` or ``"music"``."""

    def __init__(self, model: RewardModel, side: str) -> None:
        super().__init__()
        self.model, self.side = model, side

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.encode_flow(x) if self.side == "flow" else self.model.encode_music(x)


def normalization_text(config: RewardConfig) -> str:
    """The in-graph normalisations, as stored in ``flowdance.normalization``."""
    m = config.model
    return (
        f"flow: input in pixels per frame at {m.input_size}x{m.input_size} (prepare_flow), "
        f"multiplied by gain/S = {m.flow_gain}/{m.input_size} inside the graph (fractions of the frame "
        f"per frame times {m.flow_gain}); music: raw {m.n_features}-d features, standardised per column "
        "inside the graph with training-set mean/std"
        + ("; then columns 0-32 (onset strength, MFCC, chroma) to zero mean and unit RMS over each window's frames"
           if m.music_norm == "window" else "")
    )


def metadata(config: RewardConfig, provenance: Provenance) -> dict[str, str]:
    """The ``flowdance.*`` metadata props both ONNX files carry."""
    return {
        "flowdance.config": json.dumps(asdict(config.model), sort_keys=True),
        "flowdance.config_name": config.name,
        "flowdance.feature_version": provenance.feature_version,
        "flowdance.window": str(config.model.window),
        "flowdance.input_size": str(config.model.input_size),
        "flowdance.normalization": normalization_text(config),
        "flowdance.embed_dim": str(config.model.embed_dim),
        "flowdance.trained": "true" if provenance.trained else "false (random weights: for testing only)",
        "flowdance.step": str(provenance.step),
        "flowdance.manifest_hash": provenance.manifest_hash or "",
    }


def sample_inputs(config: RewardConfig, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random ``flow (batch, 2, S, S)`` of a few pixels per frame and ``music (batch, 2w+1, 35)``."""
    m = config.model
    flow = (rng.standard_normal((batch, 2, m.input_size, m.input_size)) * 2.0).astype(np.float32)
    music = rng.standard_normal((batch, 2 * m.window + 1, m.n_features)).astype(np.float32)
    return flow, music


def _export_graph(graph: nn.Module, example: torch.Tensor, path: Path, input_name: str, props: dict[str, str]) -> None:
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of dynamo, which needs onnxscript
        # (not installed here); it still exports these graphs exactly.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph,
            (example,),
            str(path),
            dynamo=False,
            input_names=[input_name],
            output_names=["h", "z"],
            dynamic_axes={input_name: {0: "batch"}, "h": {0: "batch"}, "z": {0: "batch"}},
            opset_version=OPSET,
        )
    proto = onnx.load(str(path))
    for key, value in props.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def check_parity(model: RewardModel, paths: dict[str, Path], config: RewardConfig, seed: int = 0) -> float:
    """Runs both ONNX files in onnxruntime against the torch model on fresh random input at batch
    sizes 1, 3 and 16; returns the largest abs difference over h and z, raising ExportError when
    it exceeds 1e-4."""
    rng = np.random.default_rng(seed)
    sessions = {
        name: ort.InferenceSession(str(paths[name]), providers=["CPUExecutionProvider"]) for name in ("flow", "music")
    }
    worst = 0.0
    model = model.eval()
    for batch in PARITY_BATCHES:
        flow, music = sample_inputs(config, batch, rng)
        with torch.no_grad():
            expected = {
                "flow": model.encode_flow(torch.from_numpy(flow)),
                "music": model.encode_music(torch.from_numpy(music)),
            }
        got = {
            "flow": sessions["flow"].run(["h", "z"], {"flow": flow}),
            "music": sessions["music"].run(["h", "z"], {"music": music}),
        }
        for name in ("flow", "music"):
            for output, want, have in zip(("h", "z"), expected[name], got[name]):
                if have.shape != tuple(want.shape):
                    raise ExportError(f"{paths[name].name} gives {output} of shape {have.shape}, torch {tuple(want.shape)}")
                diff = float(np.abs(have - want.numpy()).max())
                worst = max(worst, diff)
                if not diff <= PARITY_TOLERANCE:
                    raise ExportError(
                        f"parity check failed: {paths[name].name} output {output} at batch {batch} differs from "
                        f"torch by {diff:.3g} (> {PARITY_TOLERANCE})"
                    )
    return worst


def export_onnx(model: RewardModel, config: RewardConfig, out_dir: str | Path, provenance: Provenance) -> dict[str, Path]:
    """Writes ``flow_encoder.onnx``, ``music_encoder.onnx`` and ``config.json`` to ``out_dir`` and
    checks parity with onnxruntime; returns ``{"flow": ..., "music": ..., "config": ...}``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model.to("cpu").eval()
    props = metadata(config, provenance)
    paths = {"flow": out / FLOW_FILE, "music": out / MUSIC_FILE, "config": out / CONFIG_FILE}
    flow, music = sample_inputs(config, 2, np.random.default_rng(1))
    _export_graph(_EncoderGraph(model, "flow"), torch.from_numpy(flow), paths["flow"], "flow", props)
    _export_graph(_EncoderGraph(model, "music"), torch.from_numpy(music), paths["music"], "music", props)
    worst = check_parity(model, paths, config)
    summary = {"config": config.to_dict(), "provenance": asdict(provenance), "metadata": props, "parity_max_abs_diff": worst}
    paths["config"].write_text(json.dumps(summary, indent=2, sort_keys=True))
    return paths


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m dance.reward.export",
        description="Export the reward model's flow and music encoders to ONNX (with metadata) and "
        "check them against torch with onnxruntime (max abs diff <= 1e-4 at batch 1, 3, 16).",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path, help="a checkpoint written by python -m dance.reward.train")
    source.add_argument(
        "--config",
        help=f"with --untrained: export a randomly initialised model of this config ({', '.join(config_names())} or a YAML path)",
    )
    parser.add_argument(
        "--untrained",
        action="store_true",
        help="export random weights (needs --config); the metadata says the model is untrained",
    )
    parser.add_argument("--out", type=Path, required=True, help="model folder to write the .onnx files and config.json into")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random weights for --untrained (default 0)")
    args = parser.parse_args(argv)
    if args.config and not args.untrained:
        parser.error("--config exports random weights and needs --untrained (to export a trained model use --checkpoint)")
    if args.untrained and args.checkpoint:
        parser.error("--untrained takes --config, not --checkpoint")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    try:
        if args.checkpoint:
            checkpoint = load_checkpoint(args.checkpoint)
            config, model = checkpoint.config, checkpoint.model
            provenance = Provenance(
                trained=True,
                feature_version=checkpoint.feature_version,
                step=checkpoint.step,
                manifest_hash=checkpoint.manifest_hash,
                checkpoint=str(args.checkpoint),
            )
        else:
            config = load_config(args.config)
            torch.manual_seed(args.seed)
            model = build_model(config.model)
            provenance = Provenance(trained=False, feature_version=FEATURE_VERSION)
        paths = export_onnx(model, config, args.out, provenance)
    except (CheckpointError, ConfigError, ExportError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {paths['flow']}, {paths['music']} and {paths['config']} (parity checked at batch sizes {PARITY_BATCHES})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
