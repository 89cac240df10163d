"""Fixtures of the service tests: a real exported (untrained) model, a real wav, and the
reference computation done directly with onnxruntime, outside the service."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from dance.data.synth_music import synth_track


@pytest.fixture(scope="session")
def wav(tmp_path_factory):
    """3 s of synthetic music at 100 BPM, named like AIST music so it gets a tempo prior."""
    path = tmp_path_factory.mktemp("music") / "mPO2.wav"
    synth_track(path, bpm=100.0, genre="PO", seconds=3.0, seed=1)
    return path


class Reference:
    """The encoders run directly in onnxruntime, and cosine as normalise-then-dot."""

    def __init__(self, model_dir) -> None:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        self.flow = ort.InferenceSession(str(model_dir / "flow_encoder.onnx"), options, providers=["CPUExecutionProvider"])
        self.music = ort.InferenceSession(str(model_dir / "music_encoder.onnx"), options, providers=["CPUExecutionProvider"])
        props = self.flow.get_modelmeta().custom_metadata_map
        self.window = int(props["flowdance.window"])
        self.size = int(props["flowdance.input_size"])

    def encode_flow(self, prepared: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return tuple(self.flow.run(["h", "z"], {"flow": prepared.astype(np.float32)}))

    def encode_music(self, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return tuple(self.music.run(["h", "z"], {"music": windows.astype(np.float32)}))

    @staticmethod
    def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a = a / np.linalg.norm(a, axis=1, keepdims=True)
        b = b / np.linalg.norm(b, axis=1, keepdims=True)
        return np.einsum("nd,nd->n", a.astype(np.float64), b.astype(np.float64))


@pytest.fixture(scope="session")
def reference(model_dir):
    return Reference(model_dir)

