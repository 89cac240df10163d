"""The reward service's FastAPI app."""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI

from dance.reward.runtime import OnnxEncoders
from flowdance_client.proto import reward_pb2
from services.common.app import service_app
from services.reward.routers import model as model_router
from services.reward.routers import reward as reward_router
from services.reward.routers import streams as streams_router
from services.reward.routers import tracks as tracks_router
from services.reward.routers import v2 as v2_router
from services.reward.service import FlowSource, RemoteFlow, RewardService
from services.reward.settings import RewardSettings
from services.reward.tracks import TrackStorage

log = logging.getLogger("flowdance.services.reward")


def build_encoders(settings: RewardSettings) -> OnnxEncoders:
    """The encoders the settings describe; raises ModelError when the model folder cannot be served."""
    return OnnxEncoders(settings.model_dir, intra_op_threads=settings.ort_intra_op_threads, inter_op_threads=settings.ort_inter_op_threads, device=settings.device)


def create_app(
    settings: RewardSettings | None = None, encoders: OnnxEncoders | None = None, flow: FlowSource | None = None, track_store: TrackStorage | None = None,
) -> FastAPI:
    """The app. The model is loaded at start-up (ModelError stops it) unless ``encoders`` are given;
    warm-up runs in the background and /readyz answers 200 once it is done. ``flow`` and
    ``track_store``: as for RewardService (the settings' own unless given)."""
    settings = settings or RewardSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        service = RewardService(encoders or build_encoders(settings), settings, app.state.metrics, app.state.readiness, flow=flow, store=track_store)
        app.state.service = service
        app.state.doors["/reward"] = app.state.doors["/streams"] = service.admission
        # The Open Inference Protocol's models take rows from the same encoders, so the same door.
        for path in v2_router.INFER_PATHS:
            app.state.doors[path] = service.admission
        service.start()

        async def warm_up() -> None:
            try:
                await asyncio.to_thread(service.warm_up)
            except Exception as exc:  # reported on /readyz; the process stays up for /healthz
                log.exception("warm-up failed")
                app.state.readiness.set_failed(f"warm-up failed: {exc}")
            else:
                app.state.readiness.set_ready(service.describe())
                if isinstance(service.flow, RemoteFlow):
                    service.flow.start_watching()

        task = asyncio.create_task(warm_up())
        try:
            yield
        finally:
            task.cancel()
            service.stop()

    app = service_app(
        title="flowdance reward service",
        description="Dance reward cos(z_flow, z_music) from the exported ONNX encoders, micro-batched; "
        "a cache of registered music tracks with their per-frame embeddings.",
        settings=settings,
        lifespan=lifespan,
        messages=[reward_pb2.RewardRequest, reward_pb2.RewardResponse, reward_pb2.StreamRequest, reward_pb2.TrackUpload, reward_pb2.TrackInfo, reward_pb2.ModelInfo],
    )
    app.include_router(reward_router.router)
    app.include_router(tracks_router.router)
    app.include_router(streams_router.router)
    app.include_router(model_router.router)
    app.include_router(v2_router.router)
    return app
