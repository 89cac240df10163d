"""The reward runtime: an exported encoder pair in onnxruntime (its metadata checked against this
code), track ids, per-frame track embeddings and the cosine that makes them a reward.

The reward service (`services.reward`), the in-process scorer (`clients.rl.local_reward`) and the
held-out evaluation (`dance.reward.evaluate`) all score through this module, so that one model
folder gives one reward wherever it runs."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from dance.music import FEATURE_VERSION, N_FEATURES, MusicFeatures, tempo_prior

REQUIRED_METADATA = ("flowdance.config", "flowdance.config_name", "flowdance.feature_version", "flowdance.window", "flowdance.input_size", "flowdance.embed_dim")
# What dance.reward.export writes into a model folder.
FLOW_FILE = "flow_encoder.onnx"
MUSIC_FILE = "music_encoder.onnx"
# The encoders' tensors as the Open Inference Protocol names them, model -> ONNX name -> protocol
# name: the reward service's /v2 models and the Triton repository of dance.reward.triton_repo both
# use these, so one client call works against either (and music is "windows", as on /reward).
PROTOCOL_TENSORS = {
    "flow_encoder": {"flow": "flow", "h": "h_flow", "z": "z_flow"},
    "music_encoder": {"music": "windows", "h": "h_music", "z": "z_music"},
}
TRACK_ID_CHARS = 32
# Keeps the zero vector's cosine at 0 instead of NaN.
COSINE_EPS = 1e-12
EXPORT_HINT = "make one with: python -m dance.reward.export --config small --untrained --out <model dir> (or --checkpoint <run>/last.pt)"


class ModelError(RuntimeError):
    """The model folder cannot be served; the message says which file and why."""


@dataclass(frozen=True)
class ModelInfo:
    """What the ONNX metadata says about the exported model."""

    config_name: str
    config: str
    feature_version: str
    window: int
    input_size: int
    embed_dim: int
    trained: str

    def describe(self) -> str:
        return f"model {self.config_name} (window {self.window}, input {self.input_size}x{self.input_size}, trained: {self.trained})"


def session_options(intra_op_threads: int, inter_op_threads: int) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = inter_op_threads
    # The encoders are chains of convolutions/attention: nothing to gain from parallel branches.
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Between runs the intra-op threads sleep instead of spinning: the runs alternate with Python
    # work (an event loop, simulators, a learner) that needs the same few cores.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def providers(device: str) -> list[str]:
    """Execution providers for ``device`` ("auto", "cpu", "cuda"); ModelError when CUDA is asked for but absent."""
    available = ort.get_available_providers()
    if device == "cuda" and "CUDAExecutionProvider" not in available:
        raise ModelError(f"device cuda asked for, but this onnxruntime has only {', '.join(available)} (install onnxruntime-gpu)")
    if device in ("cuda", "auto") and "CUDAExecutionProvider" in available:
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return ["CPUExecutionProvider"]


def _metadata(session: ort.InferenceSession, path: Path) -> dict[str, str]:
    props = session.get_modelmeta().custom_metadata_map
    missing = [key for key in REQUIRED_METADATA if key not in props]
    if missing:
        raise ModelError(f"{path} lacks metadata {', '.join(missing)}: it was not written by dance.reward.export; {EXPORT_HINT}")
    return props


def _int_prop(props: dict[str, str], key: str, path: Path) -> int:
    try:
        return int(props[key])
    except ValueError:
        raise ModelError(f"{path}: metadata {key}={props[key]!r} is not an integer") from None


def _check_io(session: ort.InferenceSession, path: Path, input_name: str, tail: tuple[int, ...]) -> None:
    inputs = session.get_inputs()
    if len(inputs) != 1 or inputs[0].name != input_name:
        raise ModelError(f"{path} must have one input {input_name!r}, has {[i.name for i in inputs]}")
    shape = inputs[0].shape
    if len(shape) != 1 + len(tail) or tuple(shape[1:]) != tail:
        raise ModelError(f"{path}: input {input_name} has shape {shape}, the metadata implies (N, {', '.join(map(str, tail))})")
    outputs = sorted(o.name for o in session.get_outputs())
    if outputs != ["h", "z"]:
        raise ModelError(f"{path} must have outputs h and z, has {outputs}")


class OnnxEncoders:
    """flow_encoder.onnx and music_encoder.onnx of one model folder, checked to belong together.

    encode_flow: float32 (N, 2, S, S) -> h, z (N, D); encode_music: float32 (N, 2w+1, 35) -> h, z.
    ``flow_z``/``music_z`` and ``window``/``input_size``/``feature_version`` make it the
    `dance.reward.evaluate.Encoders` that evaluation takes.
    """

    def __init__(self, model_dir: str | Path, *, intra_op_threads: int = 0, inter_op_threads: int = 1, device: str = "auto") -> None:
        model_dir = Path(model_dir)
        paths = {"flow": model_dir / FLOW_FILE, "music": model_dir / MUSIC_FILE}
        missing = [str(p) for p in paths.values() if not p.is_file()]
        if missing:
            raise ModelError(f"no model at {model_dir}: missing {', '.join(missing)}; {EXPORT_HINT}")
        options = session_options(intra_op_threads, inter_op_threads)
        self.providers = providers(device)
        sessions, props = {}, {}
        for name, path in paths.items():
            try:
                sessions[name] = ort.InferenceSession(str(path), sess_options=options, providers=self.providers)
            except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types for a bad file
                raise ModelError(f"{path} is not a loadable ONNX model: {exc}") from None
            props[name] = _metadata(sessions[name], path)
        flow_props, music_props = props["flow"], props["music"]
        for key in ("flowdance.config", "flowdance.config_name", "flowdance.window", "flowdance.input_size", "flowdance.embed_dim", "flowdance.feature_version"):
            if flow_props[key] != music_props[key]:
                raise ModelError(
                    f"{paths['flow']} and {paths['music']} come from different exports: {key} is "
                    f"{flow_props[key]!r} vs {music_props[key]!r}; export both again into one folder"
                )
        if flow_props["flowdance.feature_version"] != FEATURE_VERSION:
            raise ModelError(
                f"{model_dir} was trained on music features {flow_props['flowdance.feature_version']!r}, "
                f"but this dance.music computes {FEATURE_VERSION!r}; retrain or re-export the model"
            )
        self.info = ModelInfo(
            config_name=flow_props["flowdance.config_name"],
            config=flow_props["flowdance.config"],
            feature_version=flow_props["flowdance.feature_version"],
            window=_int_prop(flow_props, "flowdance.window", paths["flow"]),
            input_size=_int_prop(flow_props, "flowdance.input_size", paths["flow"]),
            embed_dim=_int_prop(flow_props, "flowdance.embed_dim", paths["flow"]),
            trained=flow_props.get("flowdance.trained", "unknown"),
        )
        try:
            json.loads(self.info.config)
        except json.JSONDecodeError:
            raise ModelError(f"{paths['flow']}: metadata flowdance.config is not JSON") from None
        size, w = self.info.input_size, self.info.window
        _check_io(sessions["flow"], paths["flow"], "flow", (2, size, size))
        _check_io(sessions["music"], paths["music"], "music", (2 * w + 1, N_FEATURES))
        self._flow, self._music = sessions["flow"], sessions["music"]
        digest = hashlib.sha256()
        for path in paths.values():
            digest.update(path.read_bytes())
        # Names this export's embeddings: stored tracks of another model must not be served, and a
        # policy trained on one model's h^m must not be fed another's.
        self.fingerprint = digest.hexdigest()[:16]
        # What onnxruntime runs on, which may be less than what was asked for (a CUDA provider
        # whose libraries are missing falls back to the CPU).
        self.active_providers = list(self._flow.get_providers())

    def identity(self) -> dict[str, Any]:
        """The export's identity, as GET /model and `LocalRewardModel.model_info` give it
        (the fields of flowdance.ModelInfo)."""
        info = self.info
        return {
            "fingerprint": self.fingerprint, "config_name": info.config_name, "feature_version": info.feature_version,
            "window": info.window, "input_size": info.input_size, "embed_dim": info.embed_dim,
            "providers": self.active_providers, "trained": info.trained,
        }

    def encode_flow(self, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """float32 (N, 2, S, S) prepared flow -> h (N, D), z (N, D)."""
        h, z = self._flow.run(["h", "z"], {"flow": flow})
        return h, z

    def encode_music(self, music: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """float32 (N, 2w+1, 35) raw feature windows -> h (N, D), z (N, D)."""
        h, z = self._music.run(["h", "z"], {"music": music})
        return h, z

    @property
    def window(self) -> int:
        return self.info.window

    @property
    def input_size(self) -> int:
        return self.info.input_size

    @property
    def feature_version(self) -> str:
        return self.info.feature_version

    def flow_z(self, flow: np.ndarray) -> np.ndarray:
        """float32 (N, 2, S, S) prepared flow -> z (N, D)."""
        return self._flow.run(["z"], {"flow": flow})[0]

    def music_z(self, music: np.ndarray) -> np.ndarray:
        """float32 (N, 2w+1, 35) raw feature windows -> z (N, D)."""
        return self._music.run(["z"], {"music": music})[0]


class ScoreError(ValueError):
    """A request the reward model cannot score; ``status`` is the HTTP status the service answers."""

    status = 422


class UnknownTrack(ScoreError):
    """A track id that was never registered (or was dropped since)."""

    status = 404

    def __init__(self, track_id: str, item: int | None = None) -> None:
        where = f" (item {item})" if item is not None else ""
        super().__init__(f"unknown track_id {track_id!r}{where}; register the audio with POST /tracks first")


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine similarity of (N, D) arrays -> (N,) float32."""
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return (np.sum(a * b, axis=1) / np.maximum(norms, COSINE_EPS)).astype(np.float32)


def similarity(z_flow: np.ndarray, z_music: np.ndarray) -> np.ndarray:
    """The reward: cosine of (N, D) z_flow and z_music -> (N,) float32; ScoreError when it is not finite."""
    reward = cosine(z_flow, z_music)
    if not np.isfinite(reward).all():
        raise ScoreError(
            "the inputs drove the encoders out of float32 range (the similarity came out NaN); "
            "send flow in pixels per frame and raw music features"
        )
    return reward


def track_id(audio: bytes, filename: str) -> str:
    """Content hash of the audio and of the tempo prior its name implies (which changes the beats)."""
    digest = hashlib.sha256(audio)
    digest.update(f"|prior={tempo_prior(filename)}".encode())
    return digest.hexdigest()[:TRACK_ID_CHARS]


@dataclass(frozen=True)
class Track:
    """One registered track: its features and the music encoder's h, z for every frame (T, D)."""

    track_id: str
    filename: str
    music: MusicFeatures
    h: np.ndarray
    z: np.ndarray

    @property
    def frames(self) -> int:
        return len(self.music.features)

    @property
    def nbytes(self) -> int:
        return int(self.h.nbytes + self.z.nbytes + self.music.features.nbytes)


def track_rows(tracks: Mapping[str, Track | None], track_ids: Sequence[str], track_frames: Sequence[int], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """The music encoder's (h, z) rows, (N, ``dim``) each, of N (track id, frame) references into
    ``tracks`` (None for an id that is not registered): UnknownTrack, or ScoreError for a frame
    outside its track, naming the first bad item."""
    h = np.empty((len(track_ids), dim), np.float32)
    z = np.empty_like(h)
    for i, (tid, frame) in enumerate(zip(track_ids, track_frames, strict=True)):
        track = tracks.get(tid)
        if track is None:
            raise UnknownTrack(tid, i)
        if not 0 <= frame < track.frames:
            raise ScoreError(f"track_frames[{i}] = {frame} is outside track {tid} (frames 0..{track.frames - 1})")
        h[i], z[i] = track.h[frame], track.z[frame]
    return h, z
