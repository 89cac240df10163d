"""The reward service as a Ray Serve application: ``serve run deploy/ray/serve.yaml``.

Three deployments, each built from what the single-machine services already are:

- ``RewardDeployment``, the ingress: the reward service's own FastAPI app (services.reward.app
  create_app, its routes, middlewares and micro-batchers, one set per replica), autoscaled on
  ongoing requests between the configured bounds, one GPU per replica where the cluster has GPUs;
- ``FlowDeployment``: the flow service's app (services.flow.app) and its estimator, which the
  reward replicas call through a handle for the flow of frame pairs (`HandleFlow`);
- ``TrackBoard`` (services.cluster.tracks): the tracks every reward replica shares.

Each replica adds an ``X-Flowdance-Replica`` header to its answers: behind Serve's proxy nothing
else tells which replica answered.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from typing import Any, Literal

import numpy as np
import ray
from fastapi import FastAPI
from pydantic import BaseModel, Field
from ray import serve
from ray.exceptions import RayError
from ray.serve.handle import DeploymentHandle

from dance.flow import FlowError
from services.cluster.tracks import SharedTrackStore, TrackBoard
from services.common.batcher import QueueFull
from services.common.errors import ApiError
from services.common.metrics import ServiceMetrics
from services.common.validation import frame_pairs
from services.flow.app import build_estimator
from services.flow.app import create_app as create_flow_app
from services.flow.settings import FlowSettings
from services.reward.app import build_encoders
from services.reward.app import create_app as create_reward_app
from services.reward.settings import RewardSettings

log = logging.getLogger("flowdance.services.cluster")
APP_NAME = "flowdance"
REPLICA_HEADER = b"x-flowdance-replica"
WARM_UP_POLL_S = 0.1
# Frames for the flow warm-up, as services.common.flow_estimator warms its backend.
WARM_UP_SIDE = 64


class ClusterArgs(BaseModel):
    """The application's arguments (``args:`` in deploy/ray/serve.yaml). ``reward`` and ``flow`` are
    the services' settings (services/README.md), over the FLOWDANCE_* env vars of the replicas."""

    reward: dict[str, Any] = Field(default_factory=dict, description="RewardSettings of every reward replica (model_dir, max_batch, ...); flow_url and track_store do not apply.")
    flow: dict[str, Any] = Field(default_factory=dict, description="FlowSettings of every flow replica (flow_backend, flow_options, max_batch, ...).")
    min_replicas: int = Field(1, ge=0, description="Fewest reward replicas the autoscaler keeps.")
    max_replicas: int = Field(2, ge=1, description="Most reward replicas (with GPUs: at most the cluster's GPUs can start).")
    target_ongoing_requests: float = Field(8.0, gt=0, description="Requests in flight per reward replica the autoscaler aims at.")
    max_ongoing_requests: int = Field(64, ge=1, description="Requests one reward replica takes at once (the rest wait at the proxy); the micro-batcher needs several to form batches.")
    upscale_delay_s: float = Field(10.0, ge=0, description="How long load must stay above the target before a replica is added.")
    downscale_delay_s: float = Field(120.0, ge=0, description="How long load must stay below the target before a replica is removed.")
    look_back_period_s: float = Field(15.0, gt=0, description="Window over which ongoing requests are averaged for autoscaling; Serve warns below its metrics_interval_s (10 s), and says a later Ray will refuse it.")
    gpus_per_replica: float | Literal["auto"] = Field("auto", description="GPUs of one reward replica; auto: 1 when the cluster has GPUs, else 0 (CPU replicas).")
    cpus_per_replica: float = Field(1.0, ge=0, description="CPUs Ray reserves for one reward replica.")
    flow_replicas: int = Field(1, ge=1, description="Flow replicas (frame pairs -> flow is CPU work).")
    flow_cpus_per_replica: float = Field(1.0, ge=0, description="CPUs Ray reserves for one flow replica.")
    track_board_size: int = Field(256, ge=1, description="Most tracks the shared track board keeps (least recently used dropped).")
    track_board_mb: float = Field(4096.0, gt=0, description="Most MiB of track arrays the shared track board keeps.")


@dataclasses.dataclass(frozen=True)
class FlowAnswer:
    """What the flow deployment answers a handle call: the flow, or the status and message of a
    refusal. A value, not an exception: the services' ApiError does not survive Ray's
    serialisation of exceptions."""

    flow: np.ndarray | None
    status: int = 200
    message: str = ""
    retry: bool = False


class ReplicaHeader:
    """ASGI middleware (not BaseHTTPMiddleware, see docs/internals.md) naming the replica in every answer."""

    def __init__(self, app, replica: str) -> None:
        self.app = app
        self._header = (REPLICA_HEADER, replica.encode())

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_named(message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), self._header]
            await send(message)

        await self.app(scope, receive, send_named)


def _replica_name() -> str:
    """The replica's full id (``SERVE_REPLICA::app#deployment#id``), also its actor's name in the ``serve`` namespace."""
    return serve.get_replica_context().replica_id.to_full_id_str()


async def _wait_warmed_up(app: FastAPI) -> None:
    """Returns once the app has warmed up; raises if its warm-up failed. Serve sends a new replica
    requests once its first health check passes, so replicas wait here rather than answer 503."""
    readiness = app.state.readiness
    while not readiness.serving and readiness.status != "failed":
        await asyncio.sleep(WARM_UP_POLL_S)
    if not readiness.serving:
        raise RuntimeError(f"not serving: {readiness.status} {readiness.detail}")


class HandleFlow:
    """The reward service's flow source (services.reward.service.FlowSource) over a handle to the
    flow deployment. Refusals keep their status; an unreachable or failing flow deployment is 503
    with Retry-After, so clients retry (on another replica, if Serve has one)."""

    check_size = None  # the flow replicas check sizes against their own backend

    def __init__(self, handle: DeploymentHandle, retry_after_s: int, wait_s: float) -> None:
        """``wait_s``: how long warm-up waits for a flow replica that answers."""
        self._handle = handle
        self.description = f"flow deployment {handle.deployment_name!r} (Ray Serve handle)"
        self._retry = {"Retry-After": str(retry_after_s)}
        self._wait_s = wait_s

    def start(self, metrics: ServiceMetrics) -> None:
        """The flow replicas batch and count their own work."""

    def stop(self) -> None:
        """Nothing to close: the handle belongs to Serve."""

    def warm_up(self) -> None:
        """One pair through the flow deployment (blocking), retried while it answers busy."""
        frames = np.zeros((1, WARM_UP_SIDE, WARM_UP_SIDE, 3), np.uint8)
        deadline = time.monotonic() + self._wait_s
        while True:
            answer = self._handle.estimate.remote(frames, frames).result(timeout_s=self._wait_s)
            if answer.flow is not None:
                return
            if not answer.retry or time.monotonic() > deadline:
                raise RuntimeError(f"the flow deployment refused the warm-up frames: {answer.message}")
            time.sleep(WARM_UP_POLL_S)

    async def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
        try:
            answer: FlowAnswer = await self._handle.estimate.remote(frames_a, frames_b)
        except RayError as exc:
            raise ApiError(503, f"the flow deployment is unavailable ({type(exc).__name__}); retry later", self._retry) from None
        if answer.flow is None:
            raise ApiError(answer.status, f"the flow deployment refused the frames: {answer.message}", self._retry if answer.retry else None)
        # Arrays from Ray's object store are read-only; the encoders' preprocessing wants its own.
        return np.array(answer.flow)


@serve.deployment
class FlowDeployment:
    """The flow service's app in a replica, run for its lifespan (which starts, warms up and stops
    the estimator) but not served over HTTP: Serve allows one FastAPI ingress per application, the
    reward deployment. Reward replicas call `estimate` through a handle."""

    async def __init__(self, settings: dict[str, Any]) -> None:
        import torch

        self._settings = FlowSettings(**settings)
        torch.set_num_threads(self._settings.torch_threads)
        self._app = create_flow_app(self._settings, build_estimator(self._settings, upstream=lambda: self._app.state.admission.in_flight))
        self._lifespan = self._app.router.lifespan_context(self._app)
        await self._lifespan.__aenter__()

    async def __del__(self) -> None:
        await self._lifespan.__aexit__(None, None, None)

    async def estimate(self, frames_a: np.ndarray, frames_b: np.ndarray) -> FlowAnswer:
        """uint8 (N, H, W, 3) pairs -> a FlowAnswer with float32 (N, 2, H, W) flow, checked and
        admitted as POST /flow does."""
        state = self._app.state
        try:
            if not state.readiness.serving:
                return FlowAnswer(None, 503, f"flow replica not ready ({state.readiness.status})", retry=True)
            frame_pairs(frames_a, frames_b, self._settings.queue_size, state.estimator.check_size)
            with state.admission.admit(len(frames_a)):
                return FlowAnswer(await state.estimator.estimate(frames_a, frames_b))
        except ApiError as exc:
            return FlowAnswer(None, exc.status, exc.message)
        except QueueFull as exc:
            return FlowAnswer(None, 503, f"flow replica busy: {exc}", retry=True)
        except FlowError as exc:
            return FlowAnswer(None, 422, f"flow backend refused the frames: {exc}")

    async def check_health(self) -> None:
        if not self._app.state.readiness.serving:
            raise RuntimeError(f"flow replica not serving: {self._app.state.readiness.detail}")


@serve.deployment
@serve.ingress()
class RewardDeployment:
    """The reward service's app in a replica, its flow from the flow deployment and its tracks on the
    shared board. The model loads in the constructor (a ModelError fails the replica's start, and
    Serve reports it); the first health check waits for the warm-up."""

    def __init__(self, settings: dict[str, Any], flow: DeploymentHandle, board: DeploymentHandle) -> None:
        import torch

        self._settings = RewardSettings(**settings)
        torch.set_num_threads(self._settings.torch_threads)
        self._encoders = build_encoders(self._settings)
        self._flow = flow
        self._board = board

    def __serve_build_asgi_app__(self) -> FastAPI:
        self._app = create_reward_app(
            self._settings, self._encoders, flow=HandleFlow(self._flow, self._settings.retry_after_s, self._settings.flow_wait_s),
            track_store=SharedTrackStore(self._board, self._encoders.fingerprint),
        )
        # Outermost: even the door's and auth's refusals name the replica.
        self._app.add_middleware(ReplicaHeader, replica=_replica_name())
        return self._app

    async def check_health(self) -> None:
        await _wait_warmed_up(self._app)


def replica_gpus(args: ClusterArgs) -> float:
    """GPUs per reward replica: as configured, or with ``auto`` 1 when the cluster has a GPU."""
    if args.gpus_per_replica != "auto":
        return float(args.gpus_per_replica)
    return 1.0 if ray.cluster_resources().get("GPU", 0) > 0 else 0.0


def build_app(args: dict[str, Any]) -> serve.Application:
    """The application for ``serve run`` / ``serve deploy`` (import path
    ``services.cluster.app:build_app``); ``args``: ClusterArgs. Settings are checked here, so a bad
    one fails the deploy with pydantic's message instead of every replica's start."""
    config = ClusterArgs(**args)
    gpus = replica_gpus(config)
    # A CPU replica on a GPU machine must not take a GPU it was not given.
    reward = {"device": "cuda" if gpus else "cpu", **config.reward}
    for ignored in ("flow_url", "track_store"):
        if reward.pop(ignored, None):
            log.warning("reward setting %s does not apply on Ray: flow comes from the flow deployment, tracks from the track board", ignored)
    RewardSettings(**reward)
    FlowSettings(**config.flow)
    if config.min_replicas == config.max_replicas:
        scaling: dict[str, Any] = {"num_replicas": config.max_replicas}
    else:
        scaling = {"autoscaling_config": {
            "min_replicas": config.min_replicas, "max_replicas": config.max_replicas, "target_ongoing_requests": config.target_ongoing_requests,
            "upscale_delay_s": config.upscale_delay_s, "downscale_delay_s": config.downscale_delay_s, "look_back_period_s": config.look_back_period_s,
        }}
    flow = FlowDeployment.options(num_replicas=config.flow_replicas, ray_actor_options={"num_cpus": config.flow_cpus_per_replica}).bind(config.flow)
    board = TrackBoard.bind(config.track_board_size, config.track_board_mb)
    reward_deployment = RewardDeployment.options(
        max_ongoing_requests=config.max_ongoing_requests, ray_actor_options={"num_cpus": config.cpus_per_replica, "num_gpus": gpus}, **scaling,
    )
    return reward_deployment.bind(reward, flow, board)
