"""A Triton Inference Server model repository of an exported model folder, for those who serve the
encoders with Triton themselves instead of the reward service:

    python -m dance.reward.triton_repo --model-dir models/small --out triton-repo
    tritonserver --model-repository triton-repo

writes ``REPO/flow_encoder/1/model.onnx`` and ``REPO/music_encoder/1/model.onnx``, each with a
``config.pbtxt`` (platform onnxruntime_onnx, dynamic batching). The tensors are named as on the
reward service's /v2 models (dance.reward.runtime.PROTOCOL_TENSORS: flow -> h_flow, z_flow;
windows -> h_music, z_music), so one tritonclient call works against either server. Only the
encoders: the ``reward`` model of the service (flow of frames, resizing, cosine) is not ONNX.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import onnx

from dance.reward.runtime import FLOW_FILE, MUSIC_FILE, PROTOCOL_TENSORS, ModelError, OnnxEncoders

MODEL_VERSION = "1"
# ONNX element types -> Triton's; the encoders use FP32 only, the rest keeps an edited export usable.
TRITON_TYPES = {
    onnx.TensorProto.FLOAT: "TYPE_FP32",
    onnx.TensorProto.FLOAT16: "TYPE_FP16",
    onnx.TensorProto.DOUBLE: "TYPE_FP64",
    onnx.TensorProto.UINT8: "TYPE_UINT8",
    onnx.TensorProto.INT32: "TYPE_INT32",
    onnx.TensorProto.INT64: "TYPE_INT64",
    onnx.TensorProto.BOOL: "TYPE_BOOL",
}
SOURCES = {"flow_encoder": FLOW_FILE, "music_encoder": MUSIC_FILE}


def rename_tensors(model: onnx.ModelProto, names: dict[str, str]) -> onnx.ModelProto:
    """``model`` with its graph inputs and outputs renamed (ONNX name -> new name) by Identity
    nodes at either end, which leaves every internal name, subgraphs included, as it was (and
    onnxruntime folds the Identities away)."""
    renamed = onnx.ModelProto()
    renamed.CopyFrom(model)
    graph = renamed.graph
    front = []
    for value in graph.input:
        new = names.get(value.name, value.name)
        if new != value.name:
            front.append(onnx.helper.make_node("Identity", [new], [value.name], name=f"protocol_input_{new}"))
            value.name = new
    for value in graph.output:
        new = names.get(value.name, value.name)
        if new != value.name:
            graph.node.append(onnx.helper.make_node("Identity", [value.name], [new], name=f"protocol_output_{new}"))
            value.name = new
    # Nodes must stay in topological order: the input Identities go first.
    nodes = front + list(graph.node)
    del graph.node[:]
    graph.node.extend(nodes)
    onnx.checker.check_model(renamed)
    return renamed


def _tensor_config(value: onnx.ValueInfoProto) -> str:
    """One input/output entry of config.pbtxt: dims without the batch dim (Triton adds it), -1 for a dynamic one."""
    tensor = value.type.tensor_type
    if tensor.elem_type not in TRITON_TYPES:
        raise ModelError(f"tensor {value.name!r} has ONNX type {onnx.TensorProto.DataType.Name(tensor.elem_type)}, which this command does not map to Triton")
    dims = [d.dim_value if d.HasField("dim_value") else -1 for d in tensor.shape.dim[1:]]
    return f'  {{ name: "{value.name}" data_type: {TRITON_TYPES[tensor.elem_type]} dims: [ {", ".join(map(str, dims))} ] }}'


def model_config(name: str, model: onnx.ModelProto, max_batch_size: int, max_queue_delay_us: int, parameters: dict[str, str]) -> str:
    """config.pbtxt (protobuf text of Triton's ModelConfig) for one ONNX model, its tensors read from the graph."""
    entries = lambda values: ",\n".join(_tensor_config(v) for v in values)  # noqa: E731
    # json.dumps quotes and escapes as protobuf's text format reads it (a config name may be a path).
    params = "".join(f"parameters {{ key: {json.dumps(key)} value: {{ string_value: {json.dumps(value)} }} }}\n" for key, value in parameters.items())
    return (
        f'name: "{name}"\nplatform: "onnxruntime_onnx"\nmax_batch_size: {max_batch_size}\n'
        f"input [\n{entries(model.graph.input)}\n]\noutput [\n{entries(model.graph.output)}\n]\n"
        f"dynamic_batching {{ max_queue_delay_microseconds: {max_queue_delay_us} }}\n{params}"
    )


def write_repository(model_dir: Path, out: Path, *, max_batch_size: int, max_queue_delay_us: int) -> list[Path]:
    """The repository's files, written under ``out``; ModelError when ``model_dir`` is not a
    servable export (checked as the reward service checks it)."""
    encoders = OnnxEncoders(model_dir, device="cpu")
    parameters = {"fingerprint": encoders.fingerprint, "config": encoders.info.config_name, "window": str(encoders.info.window)}
    written = []
    for name, source in SOURCES.items():
        model = rename_tensors(onnx.load(str(model_dir / source)), PROTOCOL_TENSORS[name])
        version = out / name / MODEL_VERSION
        version.mkdir(parents=True, exist_ok=True)
        onnx.save(model, str(version / "model.onnx"))
        (out / name / "config.pbtxt").write_text(model_config(name, model, max_batch_size, max_queue_delay_us, parameters))
        written += [version / "model.onnx", out / name / "config.pbtxt"]
    return written


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m dance.reward.triton_repo",
        description="Write a Triton Inference Server model repository (flow_encoder, music_encoder; "
        "onnxruntime_onnx with dynamic batching) of an exported model folder. Serve it with: "
        "tritonserver --model-repository OUT",
    )
    parser.add_argument("--model-dir", type=Path, required=True, help="model folder of python -m dance.reward.export (flow_encoder.onnx, music_encoder.onnx)")
    parser.add_argument("--out", type=Path, required=True, help="repository folder to write (created if needed); the files it writes are overwritten")
    parser.add_argument("--max-batch-size", type=int, default=32, help="max_batch_size of both models: most rows Triton batches into one execution (default 32, as the reward service's max_batch)")
    parser.add_argument(
        "--max-queue-delay-us", type=int, default=5000,
        help="dynamic_batching max_queue_delay_microseconds: longest wait for more rows (default 5000, as the reward service's max_wait_ms 5)",
    )
    args = parser.parse_args(argv)
    if not args.model_dir.is_dir():
        parser.error(f"--model-dir {args.model_dir} is not a folder")
    if args.max_batch_size < 1:
        parser.error(f"--max-batch-size must be at least 1, got {args.max_batch_size}")
    if args.max_queue_delay_us < 0:
        parser.error(f"--max-queue-delay-us must be at least 0, got {args.max_queue_delay_us}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    try:
        written = write_repository(args.model_dir, args.out, max_batch_size=args.max_batch_size, max_queue_delay_us=args.max_queue_delay_us)
    except (ModelError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {', '.join(map(str, written))}; serve with: tritonserver --model-repository {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
