"""What a reward scorer answers, the errors it raises, and `RewardScorer`, the interface that the
HTTP `RewardClient` and the in-process `clients.rl.local_reward.LocalRewardModel` both implement."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np


class ServiceError(RuntimeError):
    """A service (or the in-process model standing in for one) refused; ``status`` is its HTTP status."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


class ServiceUnavailable(ServiceError):
    """The service is unreachable, not ready, or still busy after every retry."""


@dataclass(frozen=True)
class TrackInfo:
    """A track registered with POST /tracks; beats and peaks are frame indices at ``fps``."""

    track_id: str
    frames: int
    bpm: float
    beats: np.ndarray
    fps: float
    peaks: np.ndarray
    filename: str = ""


@dataclass(frozen=True)
class RewardResult:
    """similarity (N,) float32; with return_embeddings also z_flow, z_music, h_flow, h_music (N, 512)."""

    similarity: np.ndarray
    z_flow: np.ndarray | None = None
    z_music: np.ndarray | None = None
    h_flow: np.ndarray | None = None
    h_music: np.ndarray | None = None


@dataclass(frozen=True)
class RewardModelInfo:
    """Which reward model export scores: ``fingerprint`` (a hash of its two ONNX files) names it;
    ``providers`` are the onnxruntime execution providers its sessions actually run on."""

    fingerprint: str
    config_name: str
    feature_version: str
    window: int
    input_size: int
    embed_dim: int
    providers: tuple[str, ...] = ()
    trained: str = "unknown"

    @classmethod
    def from_values(cls, values: dict) -> RewardModelInfo:
        return cls(
            fingerprint=values.get("fingerprint", ""), config_name=values.get("config_name", ""), feature_version=values.get("feature_version", ""),
            window=int(values.get("window", 0)), input_size=int(values.get("input_size", 0)), embed_dim=int(values.get("embed_dim", 0)),
            providers=tuple(values.get("providers", ())), trained=values.get("trained", "unknown"),
        )


class RewardScorer(Protocol):
    """Something that scores dance rewards: the reward service's client, or a model in this process.
    Failures are `ServiceError` either way."""


    def wait_ready(self, timeout: float = 60.0) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> RewardScorer: ...

    def __exit__(self, *exc_info: object) -> None: ...

    def model_info(self) -> RewardModelInfo:
        """Which export scores (its fingerprint names it)."""
        ...

    def register_track(self, path: str | Path) -> TrackInfo:
        """Registers an audio file once; its music embeddings are computed then."""
        ...

    def track_info(self, track_id: str) -> TrackInfo: ...

    def track_embeddings(self, track_id: str) -> np.ndarray:
        """(T, D) float32 h^m of every frame of a registered track."""
        ...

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
        """Scores N steps: motion as ``frames`` uint8 (N, 2, H, W, 3) or ``flows`` float32 (N, 2, H, W);
        music as ``windows`` (N, 2w+1, 35) or ``track_ids`` (N) with ``track_frames`` (N,)."""
        ...
