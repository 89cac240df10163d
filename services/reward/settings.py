"""Settings of the reward service (env prefix FLOWDANCE_)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from services.common.settings import ServiceSettings

DEFAULT_PORT = 8000


class RewardSettings(ServiceSettings):
    """The model folder, where frame pairs get their flow, the track cache and onnxruntime."""

    port: int = Field(DEFAULT_PORT, ge=0, le=65535, description="TCP port.")
    model_dir: Path = Field(Path("models"), description="Folder with flow_encoder.onnx and music_encoder.onnx (python -m dance.reward.export).")
    flow_url: str | None = Field(None, description="URL of the flow service for frame pairs; unset: flow is computed in-process with flow_backend.")
    flow_wait_s: float = Field(120.0, ge=0, description="How long warm-up waits for the flow service at flow_url to be ready.")
    track_cache_size: int = Field(32, ge=1, description="Most tracks kept in memory (least recently used ones are dropped).")
    track_cache_mb: float = Field(1024.0, gt=0, description="Most MiB of track arrays (features and embeddings) kept in memory; least recently used tracks are dropped.")
    track_store: Path | None = Field(None, description="Folder where registered tracks are also kept on disk (per model), so a restarted service still knows them; unset: memory only.")
    track_store_mb: float = Field(4096.0, gt=0, description="Most MiB the track store may hold; least recently used tracks are removed.")
    max_track_seconds: float = Field(600.0, gt=0, description="Longest audio accepted by POST /tracks, checked from the header and while decoding (422 beyond).")
    track_slots: int = Field(2, ge=1, description="Track registrations decoded and encoded at once; more get 503 with Retry-After.")
    stream_slots: int = Field(4096, ge=1, description="Most frame streams (POST /streams) whose last frame is kept; least recently used ones are dropped (their next step gets 409 and is resent).")
    stream_cache_mb: float = Field(256.0, gt=0, description="Most MiB of last frames kept for frame streams; least recently used streams are dropped.")
    stream_ttl_s: float = Field(600.0, gt=0, description="A frame stream unused this long is forgotten.")
    flow_check_s: float = Field(1.0, gt=0, description="How often the flow service at flow_url is checked while it is down (or every 10x this while up); /readyz says not ready while it is down.")
    ort_intra_op_threads: int = Field(0, ge=0, description="onnxruntime threads inside one operator, per session; 0: onnxruntime's default (one per core).")
    ort_inter_op_threads: int = Field(1, ge=0, description="onnxruntime threads across operators, per session (graphs run sequentially, so 1 is enough).")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="auto: CUDAExecutionProvider when onnxruntime has it, else CPU.")
