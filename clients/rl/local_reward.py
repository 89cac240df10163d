"""The reward service's scoring in this process: for one machine, without starting any service.

`LocalRewardModel` is a `flowdance_client.RewardScorer`, as the HTTP `RewardClient` is, computed
with the reward service's runtime (`dance.reward.runtime`): DIS flow of the frame pairs (the
service's default backend), `prepare_flow`, the exported ONNX encoders and the cosine with the
track's per-frame z^m. So a
run against ``--reward-model <folder>`` sees the rewards a run against the service with that
folder sees, without the ~30 ms of HTTP per vectorised step that dominates on a small machine.

The service stays the way to share one model (and one GPU) between many simulators.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dance.flow import FlowError, get_backend
from dance.music import MusicError, MusicFeatures, music_features
from dance.reward.preprocess import prepare_flow
from dance.reward.runtime import ModelError, OnnxEncoders, ScoreError, Track, UnknownTrack, similarity, track_id, track_rows
from dance.reward.windows import track_windows
from flowdance_client import RewardClient, RewardModelInfo, RewardResult, RewardScorer, ServiceError, TrackInfo

MUSIC_CHUNK = 64
"""Music windows encoded per ONNX run when a track is registered."""


class LocalRewardModel:
    """An exported reward model (``model_dir`` with ``flow_encoder.onnx`` and ``music_encoder.onnx``)
    scored here. ``threads``: intra-op threads per ONNX run and DIS pairs computed at once (1 suits
    CPUs shared with simulator processes; with the simulators in this process, the cores they
    leave idle while the reward is computed). `ServiceError` for unusable models, audio or
    requests, as the client raises for the service's errors, so callers handle both the same way."""

    service = "local reward model"

    def __init__(self, model_dir: str | Path, *, flow_backend: str = "dis", threads: int = 1, device: str = "auto") -> None:
        try:
            self.encoders = OnnxEncoders(model_dir, intra_op_threads=threads, device=device)
        except ModelError as exc:
            raise ServiceError(f"cannot load the reward model: {exc}") from None
        self.flow_backend = get_backend(flow_backend, **({"threads": threads} if flow_backend == "dis" else {}))
        self.url = str(model_dir)
        self._tracks: dict[str, Track] = {}

    def wait_ready(self, timeout: float = 0.0) -> None:
        """Ready once constructed (kept for the client's interface)."""

    def close(self) -> None:
        self._tracks.clear()

    def __enter__(self) -> LocalRewardModel:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def model_info(self) -> RewardModelInfo:
        return RewardModelInfo.from_values(self.encoders.identity())

    def register_track(self, path: str | Path) -> TrackInfo:
        """Features of the audio file and the music encoder's h^m, z^m for every frame (once per content)."""
        path = Path(path)
        try:
            tid = track_id(path.read_bytes(), path.name)
        except OSError as exc:
            raise ServiceError(f"cannot read {path}: {exc.strerror}") from None
        if tid not in self._tracks:
            try:
                music = music_features(path)
            except MusicError as exc:
                raise ServiceError(str(exc)) from None
            h, z = self._encode_track(music)
            self._tracks[tid] = Track(tid, path.name, music, h, z)
        return self.track_info(tid)

    def _encode_track(self, music: MusicFeatures) -> tuple[np.ndarray, np.ndarray]:
        parts = [self.encoders.encode_music(chunk) for chunk in track_windows(music.features, self.encoders.info.window, MUSIC_CHUNK)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def _track(self, tid: str) -> Track:
        try:
            return self._tracks[tid]
        except KeyError:
            raise _service_error(UnknownTrack(tid)) from None

    def track_info(self, track_id: str) -> TrackInfo:
        track = self._track(track_id)
        music = track.music
        return TrackInfo(track.track_id, track.frames, float(music.bpm), music.beats, float(music.fps), music.peaks, track.filename)

    def track_embeddings(self, track_id: str) -> np.ndarray:
        """(T, D) float32 h^m of every frame of a registered track."""
        return self._track(track_id).h

    def flow(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        """`FlowClient.flow` here: uint8 (N, H, W, 3) RGB pairs -> float32 (N, 2, H, W) flow in
        pixels per frame, from the flow backend that ``reward(frames=...)`` uses."""
        try:
            return self.flow_backend.estimate(np.asarray(frames_a), np.asarray(frames_b))
        except FlowError as exc:
            raise ServiceError(f"flow backend refused the frames: {exc}", status=422) from None

    def reward(
        self,
        *,
        frames: np.ndarray | None = None,
        flows: np.ndarray | None = None,
        windows: np.ndarray | None = None,
        track_ids: list[str] | None = None,
        track_frames: np.ndarray | list[int] | None = None,
        return_embeddings: bool = False,
    ) -> RewardResult:
        """`RewardClient.reward`: motion as ``frames`` uint8 (N, 2, H, W, 3) or ``flows`` float32
        (N, 2, H, W); music as ``windows`` (N, 2w+1, 35) or ``track_ids`` with ``track_frames``."""
        if (frames is None) == (flows is None):
            raise ServiceError("give exactly one of frames or flows", status=422)
        if frames is not None:
            frames = np.asarray(frames)
            if frames.ndim != 5 or frames.shape[1] != 2:
                raise ValueError(f"frames must be (N, 2, H, W, 3), got shape {frames.shape}")
            flows = self.flow(frames[:, 0], frames[:, 1])
        h_flow, z_flow = self.encoders.encode_flow(prepare_flow(np.asarray(flows, dtype=np.float32), self.encoders.info.input_size))
        try:
            if windows is not None:
                h_music, z_music = self.encoders.encode_music(np.asarray(windows, dtype=np.float32))
            elif track_ids is not None and track_frames is not None:
                h_music, z_music = track_rows(self._tracks, track_ids, np.asarray(track_frames).tolist(), self.encoders.info.embed_dim)
            else:
                raise ScoreError("give the music as windows or as track_ids with track_frames")
            reward = similarity(z_flow, z_music)
        except ScoreError as exc:
            raise _service_error(exc) from None
        if not return_embeddings:
            return RewardResult(similarity=reward)
        return RewardResult(similarity=reward, z_flow=z_flow, z_music=z_music, h_flow=h_flow, h_music=h_music)


def _service_error(exc: ScoreError) -> ServiceError:
    """The error the reward service's client raises for the same refusal."""
    return ServiceError(str(exc), status=exc.status)


def reward_scorer(reward_model: str | None, reward_url: str, api_key: str | None = None, threads: int = 1) -> RewardScorer:
    """The reward model in ``reward_model`` scored in this process (on ``threads``) when it is set,
    else a client of the reward service at ``reward_url``: what ``--reward-model`` / ``--reward-url`` select."""
    if reward_model:
        return LocalRewardModel(reward_model, threads=threads)
    return RewardClient(reward_url, api_key=api_key)
