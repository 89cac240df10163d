import dataclasses
import json
import subprocess
import sys

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from dance.music import FEATURE_VERSION
from dance.reward import export
from dance.reward.config import load_config
from dance.reward.export import ExportError, Provenance, check_parity, export_onnx
from dance.reward.model import build_model

REQUIRED_PROPS = {
    "flowdance.config",
    "flowdance.config_name",
    "flowdance.feature_version",
    "flowdance.window",
    "flowdance.input_size",
    "flowdance.normalization",
    "flowdance.embed_dim",
}


def _run(*args):
    return subprocess.run([sys.executable, "-m", "dance.reward.export", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def untrained_small(tmp_path_factory):
    out = tmp_path_factory.mktemp("model")
    result = _run("--config", "small", "--untrained", "--seed", "3", "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out


def test_untrained_export_writes_both_graphs_with_the_documented_names_and_metadata(untrained_small):
    for name, input_name, shape in (("flow_encoder.onnx", "flow", [2, 64, 64]), ("music_encoder.onnx", "music", [121, 35])):
        proto = onnx.load(str(untrained_small / name))
        assert proto.opset_import[0].version >= 17
        (graph_input,) = proto.graph.input
        assert graph_input.name == input_name
        dims = graph_input.type.tensor_type.shape.dim
        assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == shape  # dynamic batch axis
        assert [o.name for o in proto.graph.output] == ["h", "z"]
        props = {p.key: p.value for p in proto.metadata_props}
        assert REQUIRED_PROPS <= set(props)
        assert props["flowdance.config_name"] == "small"
        assert props["flowdance.window"] == "60" and props["flowdance.input_size"] == "64"
        assert props["flowdance.embed_dim"] == "512"
        assert props["flowdance.feature_version"] == FEATURE_VERSION
        assert props["flowdance.trained"].startswith("false")
        assert json.loads(props["flowdance.config"])["flow_encoder"] == "cnn"
    summary = json.loads((untrained_small / "config.json").read_text())
    assert summary["provenance"]["trained"] is False and summary["config"]["name"] == "small"


@pytest.mark.parametrize("batch", [1, 3, 16])
def test_onnx_files_reproduce_the_torch_model_built_from_the_same_seed(untrained_small, batch):
    # A second route to the same weights: rebuild the model in-process with the CLI's seed.
    torch.manual_seed(3)
    model = build_model(load_config("small").model).eval()
    rng = np.random.default_rng(100 + batch)
    flow = (rng.standard_normal((batch, 2, 64, 64)) * 3).astype(np.float32)
    music = rng.standard_normal((batch, 121, 35)).astype(np.float32)
    flow_session = ort.InferenceSession(str(untrained_small / "flow_encoder.onnx"), providers=["CPUExecutionProvider"])
    music_session = ort.InferenceSession(str(untrained_small / "music_encoder.onnx"), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        want_flow = [t.numpy() for t in model.encode_flow(torch.from_numpy(flow))]
        want_music = [t.numpy() for t in model.encode_music(torch.from_numpy(music))]
    for have, want in zip(flow_session.run(["h", "z"], {"flow": flow}) + music_session.run(["h", "z"], {"music": music}), want_flow + want_music):
        assert have.shape == (batch, 512)
        assert np.abs(have - want).max() <= 1e-4


def test_parity_check_fails_loudly_when_the_files_do_not_match_the_model(untrained_small):
    config = load_config("small")
    torch.manual_seed(3)
    model = build_model(config.model)
    paths = {"flow": untrained_small / "flow_encoder.onnx", "music": untrained_small / "music_encoder.onnx"}
    assert check_parity(model, paths, config) <= 1e-4
    with torch.no_grad():
        model.music_head[2].bias += 1e-3
    with pytest.raises(ExportError, match="music_encoder.onnx output z"):
        check_parity(model, paths, config)


def test_music_standardisation_is_inside_the_graph(tmp_path):
    config = load_config("small")
    torch.manual_seed(0)
    model = build_model(config.model)
    mean = np.linspace(-2, 2, 35).astype(np.float32)
    std = np.linspace(0.5, 3, 35).astype(np.float32)
    model.music_encoder.set_feature_stats(mean, std)
    paths = export_onnx(model, config, tmp_path, Provenance(trained=False, feature_version=FEATURE_VERSION))
    session = ort.InferenceSession(str(paths["music"]), providers=["CPUExecutionProvider"])
    raw = np.random.default_rng(0).standard_normal((2, 121, 35)).astype(np.float32) * std + mean
    # Feeding raw features to the exported graph equals feeding standardised ones to a model
    # whose statistics are the identity.
    model.music_encoder.set_feature_stats(np.zeros(35), np.ones(35))
    with torch.no_grad():
        _, want = model.eval().encode_music(torch.from_numpy((raw - mean) / std))
    np.testing.assert_allclose(session.run(["z"], {"music": raw})[0], want.numpy(), atol=1e-4)


def test_window_normalised_music_encoder_exports_with_parity(tmp_path):
    config = load_config("small")
    config = dataclasses.replace(config, model=dataclasses.replace(config.model, music_norm="window"))
    torch.manual_seed(0)
    model = build_model(config.model)
    paths = export_onnx(model, config, tmp_path, Provenance(trained=False, feature_version=FEATURE_VERSION))
    session = ort.InferenceSession(str(paths["music"]), providers=["CPUExecutionProvider"])
    raw = np.random.default_rng(1).standard_normal((3, 121, 35)).astype(np.float32)
    with torch.no_grad():
        _, want = model.eval().encode_music(torch.from_numpy(raw))
    np.testing.assert_allclose(session.run(["z"], {"music": raw})[0], want.numpy(), atol=1e-4)
    written = json.loads((tmp_path / "config.json").read_text())
    assert written["config"]["model"]["music_norm"] == "window"
    assert "unit RMS over each window" in written["metadata"]["flowdance.normalization"]


def test_cli_refuses_bad_requests_with_a_message(capsys):
    with pytest.raises(SystemExit) as stopped:
        export.main(["--config", "small", "--out", "x"])
    assert stopped.value.code == 2 and "needs --untrained" in capsys.readouterr().err
    assert export.main(["--config", "no-such-config", "--untrained", "--out", "x"]) == 1
    assert capsys.readouterr().err == "error: no config named 'no-such-config'; known names: paper, small\n"
    assert export.main(["--checkpoint", "missing.pt", "--out", "x"]) == 1
    assert capsys.readouterr().err == "error: checkpoint missing.pt does not exist\n"


@pytest.mark.slow
def test_paper_config_exports_with_parity(tmp_path):
    result = _run("--config", "paper", "--untrained", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    proto = onnx.load(str(tmp_path / "flow_encoder.onnx"))
    assert [d.dim_value for d in proto.graph.input[0].type.tensor_type.shape.dim[1:]] == [2, 224, 224]
