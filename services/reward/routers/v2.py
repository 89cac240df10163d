"""The Open Inference Protocol (KServe v2) on the reward service, beside its own routes, so that
tritonclient, KServe and Seldon clients can call it: health, server and model metadata, and
inference on three models.

- ``flow_encoder``: flow FP32 (N, 2, S, S), already prepared at the model's input size -> h_flow,
  z_flow FP32 (N, D); through the service's flow-encoder micro-batcher.
- ``music_encoder``: windows FP32 (N, 2w+1, 35) -> h_music, z_music FP32 (N, D); through the
  music-encoder micro-batcher.
- ``reward``: flows FP32 (N, 2, H, W) in pixels per frame, or frames_a + frames_b UINT8
  (N, H, W, 3); and windows FP32 (N, 2w+1, 35) -> similarity FP32 (N,). The same query checks and
  `RewardService.score` as POST /reward, so both give the same numbers and the same refusals.

Every model's rows pass the service's admission (and its door, app.state.doors) first. Errors are
``{"error": message}`` (services.common.errors.error_response does that for every /v2 path); a
request the models refuse (422 on /reward) is a 400 here, as the protocol has it.
"""

from __future__ import annotations

import functools
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response

from dance.music import N_FEATURES
from dance.reward.runtime import PROTOCOL_TENSORS
from services.common import inference_protocol as oip
from services.common.app import require_ready
from services.common.errors import ApiError, read_body
from services.common.offload import INLINE_BYTES, INLINE_VALUES
from services.common.validation import batch_count, finite_floats
from services.reward.query import parse_reward_query
from services.reward.service import RewardService

SERVER_NAME = "flowdance-reward"
MODEL_VERSION = "1"
# The paths whose POSTs the door guards with the service's admission (services.reward.app).
INFER_PATHS = ("/v2/models/{model_name}/infer", "/v2/models/{model_name}/versions/{model_version}/infer")
# Float inputs are cast to float32 by the models' checks (validation.finite_floats), as on /reward.
FLOATS = ("FP16", "FP64")

Run = Callable[[RewardService, dict[str, np.ndarray]], Awaitable[dict[str, np.ndarray]]]


@dataclass(frozen=True)
class Model:
    """One model of the protocol: its tensors as metadata lists them and how it is computed."""

    name: str
    platform: str
    inputs: tuple[oip.TensorSpec, ...]
    outputs: tuple[oip.TensorSpec, ...]
    run: Run

    def metadata(self, parameters: dict[str, Any]) -> dict[str, Any]:
        return {
            "name": self.name,
            "versions": [MODEL_VERSION],
            "platform": self.platform,
            "inputs": [spec.metadata() for spec in self.inputs],
            "outputs": [spec.metadata() for spec in self.outputs],
            "parameters": parameters,
        }


def _encoder(model: str) -> Run:
    """How an encoder model runs: its float rows (N, ...) through the service's micro-batcher of the
    same name (service.flow_encoder, service.music_encoder) -> h, z (N, D), admitted first like the
    rows of a /reward request, since they take the same encoders' time."""
    names = PROTOCOL_TENSORS[model]
    source = names[next(n for n in names if n not in ("h", "z"))]

    async def run(service: RewardService, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        rows = finite_floats(inputs[source], source)
        with service.admission.admit(batch_count(len(rows), source, service.settings.queue_size)):
            h, z = await getattr(service, model).run(rows)
        return {names["h"]: h, names["z"]: z}

    return run


async def _reward(service: RewardService, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    settings = service.settings
    query = parse_reward_query(inputs, window=service.encoders.info.window, max_items=settings.queue_size, check_size=service.flow.check_size)
    return {"similarity": (await service.score(query))["similarity"]}


@functools.lru_cache(maxsize=8)
def _models(window: int, size: int, dim: int) -> dict[str, Model]:
    """The three models of an export with window w, input size S and embedding dim D."""
    fp32 = functools.partial(oip.TensorSpec, datatype="FP32", accepts=FLOATS)
    flow, music = PROTOCOL_TENSORS["flow_encoder"], PROTOCOL_TENSORS["music_encoder"]
    windows = fp32(name=music["music"], shape=(-1, 2 * window + 1, N_FEATURES))
    embeddings = lambda names: tuple(oip.TensorSpec(names[n], "FP32", (-1, dim)) for n in ("h", "z"))  # noqa: E731
    return {
        "flow_encoder": Model("flow_encoder", "onnxruntime_onnx", (fp32(name=flow["flow"], shape=(-1, 2, size, size)),), embeddings(flow), _encoder("flow_encoder")),
        "music_encoder": Model("music_encoder", "onnxruntime_onnx", (windows,), embeddings(music), _encoder("music_encoder")),
        # An ensemble in Triton's words: flow (from frames), resizing, both encoders and the cosine.
        "reward": Model(
            "reward",
            "ensemble",
            (
                fp32(name="flows", shape=(-1, 2, -1, -1), optional=True),
                oip.TensorSpec("frames_a", "UINT8", (-1, -1, -1, 3), optional=True),
                oip.TensorSpec("frames_b", "UINT8", (-1, -1, -1, 3), optional=True),
                fp32(name="windows", shape=windows.shape),
            ),
            (oip.TensorSpec("similarity", "FP32", (-1,)),),
            _reward,
        ),
    }


def _model(request: Request, model_name: str, model_version: str | None) -> Model:
    """The named model; 404 for a name or version the service does not have."""
    info = request.app.state.service.encoders.info
    models = _models(info.window, info.input_size, info.embed_dim)
    if model_name not in models:
        raise ApiError(404, f"unknown model {model_name!r}; this service has {', '.join(models)}")
    if model_version not in (None, "", MODEL_VERSION):
        raise ApiError(404, f"model {model_name!r} has no version {model_version!r}; it has version {MODEL_VERSION}")
    return models[model_name]


def _not_ready(request: Request, what: str) -> JSONResponse:
    readiness = request.app.state.readiness
    message = f"{what} is not ready ({readiness.status}) {readiness.detail}".strip()
    return JSONResponse({"error": message}, status_code=503, headers={"Retry-After": str(request.app.state.settings.retry_after_s)})


def _header_length(request: Request) -> int | None:
    value = request.headers.get(oip.HEADER_LENGTH)
    if value is None:
        return None
    if not value.isdigit():
        raise ApiError(400, f"{oip.HEADER_LENGTH} must be a byte count, got {value[:40]!r}")
    return int(value)


async def _decode(request: Request, body: bytes, header_length: int | None) -> oip.InferRequest:
    """The request, decoded inline when its JSON is small (binary tensors cost a copy, not a parse),
    else in the JSON worker process: json holds the GIL for a whole body, which would stall the loop."""
    try:
        if (len(body) if header_length is None else header_length) <= INLINE_BYTES:
            return oip.decode_request(body, header_length)
        return await request.app.state.offload.in_worker(oip.decode_request, body, header_length)
    except oip.ProtocolError as exc:
        raise ApiError(400, str(exc)) from None


async def _encode_answer(request: Request, outputs: list[tuple[str, np.ndarray, bool]], model: Model, request_id: str | None) -> tuple[bytes, int | None]:
    """The answer body; large JSON answers are written in the worker process, like large bodies are read."""
    json_values = sum(array.size for _, array, binary in outputs if not binary)
    if json_values <= INLINE_VALUES:
        return oip.encode_response(model.name, MODEL_VERSION, outputs, request_id)
    return await request.app.state.offload.in_worker(oip.encode_response, model.name, MODEL_VERSION, outputs, request_id)


router = APIRouter(prefix="/v2", tags=["open inference protocol"])
_ERRORS = {status: {"description": 'Open Inference Protocol error: {"error": message}', "content": {oip.JSON_MEDIA: {}}} for status in (400, 401, 404, 413, 502, 503)}
_EMPTY = {200: {"description": "ready (empty body)"}}
_INFER_BODY = {
    "requestBody": {
        "description": "Open Inference Protocol inference request: JSON, or (with Inference-Header-Content-Length) a JSON header followed by binary tensors",
        "content": {oip.JSON_MEDIA: {"schema": {"type": "object"}}, oip.BINARY_MEDIA: {"schema": {"type": "string", "format": "binary"}}},
    }
}


@router.get("/health/live", responses=_EMPTY, summary="The process is alive (never needs auth)")
async def live() -> Response:
    return Response(status_code=200)


@router.get("/health/ready", responses={**_EMPTY, **_ERRORS}, summary="200 once the models are warmed up and the services they depend on answer, else 503")
async def ready(request: Request) -> Response:
    return Response(status_code=200) if request.app.state.readiness.ready else _not_ready(request, "the service")


@router.get("", responses={200: {"description": "server metadata"}, **_ERRORS}, summary="Server metadata: name, version, protocol extensions")
async def server_metadata(request: Request) -> dict[str, Any]:
    return {"name": SERVER_NAME, "version": request.app.version, "extensions": ["binary_tensor_data"]}


@router.get("/models/{model_name}", responses={200: {"description": "model metadata"}, **_ERRORS}, summary="Model metadata: versions, platform, tensors")
@router.get("/models/{model_name}/versions/{model_version}", responses={200: {"description": "model metadata"}, **_ERRORS}, include_in_schema=False)
async def model_metadata(request: Request, model_name: str, model_version: str | None = None) -> dict[str, Any]:
    model = _model(request, model_name, model_version)
    encoders = request.app.state.service.encoders
    # The fingerprint names the export (a hash of its ONNX files): it tells two deployments apart.
    parameters = {"fingerprint": encoders.fingerprint, "config": encoders.info.config_name, "window": encoders.info.window, "input_size": encoders.info.input_size}
    return model.metadata(parameters)


@router.get("/models/{model_name}/ready", responses={**_EMPTY, **_ERRORS}, summary="200 once the model is warmed up, else 503")
@router.get("/models/{model_name}/versions/{model_version}/ready", responses={**_EMPTY, **_ERRORS}, include_in_schema=False)
async def model_ready(request: Request, model_name: str, model_version: str | None = None) -> Response:
    model = _model(request, model_name, model_version)
    return Response(status_code=200) if request.app.state.readiness.serving else _not_ready(request, f"model {model.name!r}")


@router.post(INFER_PATHS[0].removeprefix("/v2"), dependencies=[Depends(require_ready)], openapi_extra=_INFER_BODY, responses={200: {"description": "inference response"}, **_ERRORS},
             summary="Inference (JSON tensors or the binary tensor data extension)")
@router.post(INFER_PATHS[1].removeprefix("/v2"), dependencies=[Depends(require_ready)], openapi_extra=_INFER_BODY, include_in_schema=False)
async def infer(request: Request, model_name: str, model_version: str | None = None) -> Response:
    """Decodes the tensors, checks them against the model's metadata, runs the model and answers
    the requested outputs, each as JSON data or as a binary blob after the JSON header."""
    model = _model(request, model_name, model_version)
    service: RewardService = request.app.state.service
    header_length = _header_length(request)
    if request.headers.get("content-encoding", "identity") != "identity":
        raise ApiError(400, f"Content-Encoding {request.headers['content-encoding']!r} is not served; send the body uncompressed")
    body, _ = await read_body(request, service.settings.max_body_bytes, accepted=None)
    decoded = await _decode(request, body, header_length)
    try:
        inputs = oip.match_inputs(decoded.inputs, model.inputs, model.name)
        wanted = oip.select_outputs(decoded, model.outputs, model.name)
    except oip.ProtocolError as exc:
        raise ApiError(400, str(exc)) from None
    try:
        results = await model.run(service, inputs)
    except ApiError as exc:
        if exc.status != 422:
            raise
        raise ApiError(400, exc.message, exc.headers) from None
    answer, length = await _encode_answer(request, [(name, results[name], binary) for name, binary in wanted], model, decoded.id)
    if length is None:
        return Response(answer, media_type=oip.JSON_MEDIA)
    return Response(answer, media_type=oip.BINARY_MEDIA, headers={oip.HEADER_LENGTH: str(length)})
