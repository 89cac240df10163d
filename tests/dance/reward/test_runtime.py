"""OnnxEncoders refuses model folders whose ONNX files do not belong together or to this code."""

from __future__ import annotations

import shutil

import numpy as np
import onnx
import pytest

from dance.reward.runtime import ModelError, OnnxEncoders, providers


def copy_with(model_dir, tmp_path, file: str, **props: str):
    """A copy of the model folder whose ``file`` has the given metadata values changed."""
    out = tmp_path / "model"
    shutil.copytree(model_dir, out)
    model = onnx.load(str(out / file))
    for entry in model.metadata_props:
        if entry.key in props:
            entry.value = props[entry.key]
    onnx.save(model, str(out / file))
    return out


def test_loads_the_exported_pair_and_reads_its_metadata(model_dir):
    encoders = OnnxEncoders(model_dir, intra_op_threads=1)
    assert (encoders.info.config_name, encoders.info.window, encoders.info.input_size, encoders.info.embed_dim) == ("small", 60, 64, 512)
    assert encoders.providers == ["CPUExecutionProvider"]  # this machine's onnxruntime has no CUDA
    h, z = encoders.encode_music(np.zeros((2, 121, 35), np.float32))
    assert h.shape == z.shape == (2, 512)


@pytest.mark.parametrize(
    "file,props,message",
    [
        ("music_encoder.onnx", {"flowdance.window": "30"}, "come from different exports: flowdance.window is '60' vs '30'"),
        ("flow_encoder.onnx", {"flowdance.config_name": "paper"}, "flowdance.config_name is 'paper' vs 'small'"),
    ],
)
def test_files_from_different_exports_are_refused(model_dir, tmp_path, file, props, message):
    with pytest.raises(ModelError, match="different exports") as error:
        OnnxEncoders(copy_with(model_dir, tmp_path, file, **props))
    assert message in str(error.value)


def test_a_model_of_another_feature_version_is_refused(model_dir, tmp_path):
    changed = copy_with(model_dir, tmp_path, "flow_encoder.onnx", **{"flowdance.feature_version": "aist35-v0"})
    changed = copy_with(changed, tmp_path / "again", "music_encoder.onnx", **{"flowdance.feature_version": "aist35-v0"})
    with pytest.raises(ModelError, match="trained on music features 'aist35-v0', but this dance.music computes 'aist35-v1'"):
        OnnxEncoders(changed)


def test_missing_and_corrupt_files_are_named(model_dir, tmp_path):
    with pytest.raises(ModelError, match="missing .*music_encoder.onnx; make one with: python -m dance.reward.export"):
        empty = tmp_path / "empty"
        empty.mkdir()
        shutil.copy(model_dir / "flow_encoder.onnx", empty)
        OnnxEncoders(empty)
    broken = tmp_path / "broken"
    shutil.copytree(model_dir, broken)
    (broken / "music_encoder.onnx").write_bytes(b"not onnx")
    with pytest.raises(ModelError, match="music_encoder.onnx is not a loadable ONNX model"):
        OnnxEncoders(broken)


def test_asking_for_cuda_without_it_is_an_error():
    with pytest.raises(ModelError, match="device cuda asked for"):
        providers("cuda")
    assert providers("auto") == providers("cpu") == ["CPUExecutionProvider"]
