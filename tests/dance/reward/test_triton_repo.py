"""python -m dance.reward.triton_repo: the repository's files, configs that agree with the ONNX
graphs (parsed as Triton's ModelConfig), renamed models that compute what the export does."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from google.protobuf import text_format
from tritonclient.grpc import model_config_pb2

from dance.reward import triton_repo
from dance.reward.runtime import PROTOCOL_TENSORS, OnnxEncoders


@pytest.fixture(scope="module")
def repo(model_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("triton") / "repo"
    assert triton_repo.main(["--model-dir", str(model_dir), "--out", str(out), "--max-batch-size", "8", "--max-queue-delay-us", "250"]) == 0
    return out


def _config(repo, name: str) -> model_config_pb2.ModelConfig:
    return text_format.Parse((repo / name / "config.pbtxt").read_text(), model_config_pb2.ModelConfig())


def _dims(value: onnx.ValueInfoProto) -> list[int]:
    return [d.dim_value if d.HasField("dim_value") else -1 for d in value.type.tensor_type.shape.dim]


@pytest.mark.parametrize("name", ["flow_encoder", "music_encoder"])
def test_config_names_and_dims_match_the_onnx_graph(repo, model_dir, name):
    model = onnx.load(str(repo / name / "1" / "model.onnx"))
    config = _config(repo, name)
    assert config.name == name and config.platform == "onnxruntime_onnx" and config.max_batch_size == 8
    assert config.dynamic_batching.max_queue_delay_microseconds == 250
    assert config.parameters["fingerprint"].string_value == OnnxEncoders(model_dir, device="cpu").fingerprint
    for entries, values in ((config.input, model.graph.input), (config.output, model.graph.output)):
        assert [(e.name, [-1, *e.dims]) for e in entries] == [(v.name, _dims(v)) for v in values]
        assert all(e.data_type == model_config_pb2.TYPE_FP32 for e in entries)
    names = PROTOCOL_TENSORS[name]
    assert [e.name for e in config.input] + [e.name for e in config.output] == [names[k] for k in names]


def test_renamed_models_compute_what_the_export_does(repo, model_dir):
    encoders = OnnxEncoders(model_dir, intra_op_threads=1, device="cpu")
    windows = np.random.default_rng(0).standard_normal((3, 2 * encoders.window + 1, 35)).astype(np.float32)
    session = ort.InferenceSession(str(repo / "music_encoder" / "1" / "model.onnx"), providers=["CPUExecutionProvider"])
    h, z = session.run(["h_music", "z_music"], {"windows": windows})
    expected_h, expected_z = encoders.encode_music(windows)
    np.testing.assert_array_equal(h, expected_h)
    np.testing.assert_array_equal(z, expected_z)


def test_help_documents_every_flag(capsys):
    with pytest.raises(SystemExit) as done:
        triton_repo.main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--model-dir", "--out", "--max-batch-size", "--max-queue-delay-us"):
        assert flag in text


@pytest.mark.parametrize(
    "args,message",
    [
        ([], "the following arguments are required: --model-dir, --out"),
        (["--model-dir", "/nonexistent", "--out", "x"], "is not a folder"),
        (["--model-dir", ".", "--out", "x", "--max-batch-size", "0"], "--max-batch-size must be at least 1"),
        (["--model-dir", ".", "--out", "x", "--max-queue-delay-us", "-1"], "--max-queue-delay-us must be at least 0"),
    ],
)
def test_usage_errors_exit_2_with_a_message(capsys, args, message):
    with pytest.raises(SystemExit) as done:
        triton_repo.main(args)
    assert done.value.code == 2 and message in capsys.readouterr().err


def test_a_folder_without_a_model_is_an_error_not_a_traceback(tmp_path, capsys):
    assert triton_repo.main(["--model-dir", str(tmp_path), "--out", str(tmp_path / "repo")]) == 1
    assert "no model at" in capsys.readouterr().err and not (tmp_path / "repo").exists()
