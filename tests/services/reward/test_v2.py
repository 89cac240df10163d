"""The Open Inference Protocol (KServe v2) routes of the reward service, over real HTTP with a real
exported ONNX model, called through tritonclient (a standard client, not ours); the numbers are
checked against the encoders run directly and against POST /reward."""

from __future__ import annotations

import json
import re
import struct

import httpx
import numpy as np
import pytest
import tritonclient.http as triton
from tritonclient.utils import InferenceServerException

from dance.reward.preprocess import prepare_flow
from dance.reward.runtime import OnnxEncoders
from flowdance_client import RewardClient
from services.common import inference_protocol as oip
from services.common.server import ServerThread
from services.reward.app import create_app
from tests.services.reward.support import BODY_LIMIT, settings_for

TOLERANCE = 1e-5
W = 121  # 2w+1 of the small config


@pytest.fixture(scope="module")
def app(model_dir):
    return create_app(settings_for(model_dir))


@pytest.fixture(scope="module")
def server(app):
    with ServerThread(app) as running:
        with RewardClient(running.url) as client:
            client.wait_ready(60)
        yield running


@pytest.fixture(scope="module")
def client(server):
    with triton.InferenceServerClient(server.url.removeprefix("http://")) as oip_client:
        yield oip_client


@pytest.fixture(scope="module")
def encoders(model_dir):
    """The encoders run directly, outside the service: the independent computation."""
    return OnnxEncoders(model_dir, intra_op_threads=1, device="cpu")


def _input(name: str, array: np.ndarray, binary: bool, datatype: str | None = None) -> triton.InferInput:
    tensor = triton.InferInput(name, list(array.shape), datatype or {np.float32: "FP32", np.float16: "FP16", np.uint8: "UINT8", np.int64: "INT64"}[array.dtype.type])
    tensor.set_data_from_numpy(array, binary_data=binary)
    return tensor


def _outputs(binary: bool, *names: str) -> list[triton.InferRequestedOutput]:
    return [triton.InferRequestedOutput(name, binary_data=binary) for name in names]


def _metric(url: str, name: str, **labels: str) -> float:
    text = httpx.get(f"{url}/metrics").text
    selector = ",".join(f'{k}="{v}"' for k, v in labels.items())
    total = 0.0
    for match in re.finditer(rf"^{re.escape(name)}\{{([^}}]*)\}} ([0-9.e+-]+)$", text, re.MULTILINE):
        if all(part in match.group(1) for part in selector.split(",")):
            total += float(match.group(2))
    return total


# --- the codec alone ----------------------------------------------------------------------


@pytest.mark.parametrize("datatype", ["FP32", "FP16", "FP64", "UINT8", "INT64", "INT32", "BOOL"])
def test_codec_round_trips_a_datatype_as_json_and_as_binary(datatype):
    dtype = oip.DATATYPES[datatype]
    array = (np.arange(24).reshape(2, 3, 4) % 7).astype(dtype.newbyteorder("="))
    body, length = oip.encode_response("m", "1", [("a", array, True), ("b", array, False), ("c", array[:1], True)])
    header = json.loads(body[:length])
    sizes = [o["parameters"]["binary_data_size"] for o in header["outputs"] if "parameters" in o]
    assert sizes == [array.nbytes, array[:1].nbytes] and len(body) == length + sum(sizes)
    # The answer's layout is a request's too: decoding it gives the arrays back, binary and JSON alike.
    request = body.replace(b'"outputs"', b'"inputs"', 1)
    decoded = oip.decode_request(request, length + len(request) - len(body))
    assert [(t.name, t.datatype) for t in decoded.inputs] == [("a", datatype), ("b", datatype), ("c", datatype)]
    for tensor, expected in zip(decoded.inputs, (array, array, array[:1])):
        np.testing.assert_array_equal(tensor.array, expected)
        assert tensor.array.dtype == expected.dtype


# --- health and metadata --------------------------------------------------------------------


def test_health_and_server_metadata(client, server):
    assert client.is_server_live() and client.is_server_ready()
    meta = client.get_server_metadata()
    assert meta["name"] == "flowdance-reward" and "binary_tensor_data" in meta["extensions"] and meta["version"]
    for name in ("flow_encoder", "music_encoder", "reward"):
        assert client.is_model_ready(name) and client.is_model_ready(name, model_version="1")
    assert httpx.get(f"{server.url}/v2/models/nope/ready").status_code == 404
    assert httpx.get(f"{server.url}/v2/models/reward/versions/2/ready").status_code == 404


def test_model_metadata_lists_tensors_with_a_batch_dim_and_the_exports_fingerprint(client, encoders):
    size, dim = encoders.input_size, encoders.info.embed_dim
    flow = client.get_model_metadata("flow_encoder")
    assert flow["name"] == "flow_encoder" and flow["versions"] == ["1"] and flow["platform"] == "onnxruntime_onnx"
    assert flow["inputs"] == [{"name": "flow", "datatype": "FP32", "shape": [-1, 2, size, size]}]
    assert flow["outputs"] == [{"name": "h_flow", "datatype": "FP32", "shape": [-1, dim]}, {"name": "z_flow", "datatype": "FP32", "shape": [-1, dim]}]
    assert flow["parameters"]["fingerprint"] == encoders.fingerprint
    music = client.get_model_metadata("music_encoder", model_version="1")
    assert music["inputs"] == [{"name": "windows", "datatype": "FP32", "shape": [-1, W, 35]}]
    assert [o["name"] for o in music["outputs"]] == ["h_music", "z_music"]
    reward = client.get_model_metadata("reward")
    assert {i["name"]: i["shape"] for i in reward["inputs"]} == {"flows": [-1, 2, -1, -1], "frames_a": [-1, -1, -1, 3], "frames_b": [-1, -1, -1, 3], "windows": [-1, W, 35]}
    assert reward["outputs"] == [{"name": "similarity", "datatype": "FP32", "shape": [-1]}]


# --- inference --------------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "json"])
def test_flow_encoder_matches_onnxruntime(client, encoders, binary):
    rng = np.random.default_rng(1)
    flow = rng.standard_normal((3, 2, encoders.input_size, encoders.input_size)).astype(np.float32)
    result = client.infer("flow_encoder", [_input("flow", flow, binary)], outputs=_outputs(binary, "z_flow", "h_flow"), request_id="abc")
    h, z = encoders.encode_flow(flow)
    np.testing.assert_allclose(result.as_numpy("h_flow"), h, atol=TOLERANCE)
    np.testing.assert_allclose(result.as_numpy("z_flow"), z, atol=TOLERANCE)
    response = result.get_response()
    assert response["model_name"] == "flow_encoder" and response["model_version"] == "1" and response["id"] == "abc"
    assert [o["name"] for o in response["outputs"]] == ["z_flow", "h_flow"]  # the requested order


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "json"])
def test_music_encoder_matches_onnxruntime_with_every_output_by_default(client, encoders, binary):
    windows = np.random.default_rng(2).standard_normal((4, W, 35)).astype(np.float32)
    # No outputs named: tritonclient then asks for every output in binary (binary_data_output).
    result = client.infer("music_encoder", [_input("windows", windows, binary)])
    h, z = encoders.encode_music(windows)
    np.testing.assert_allclose(result.as_numpy("h_music"), h, atol=TOLERANCE)
    np.testing.assert_allclose(result.as_numpy("z_music"), z, atol=TOLERANCE)


def test_reward_on_flows_equals_post_reward_and_the_cosine_by_hand(client, server, encoders, reference):
    rng = np.random.default_rng(3)
    flows = (rng.standard_normal((3, 2, 30, 40)) * 3).astype(np.float32)
    windows = rng.standard_normal((3, W, 35)).astype(np.float32)
    result = client.infer("reward", [_input("flows", flows, True), _input("windows", windows, False)], outputs=_outputs(True, "similarity"))
    similarity = result.as_numpy("similarity")
    assert similarity.dtype == np.float32 and similarity.shape == (3,)
    with RewardClient(server.url) as ours:
        np.testing.assert_array_equal(similarity, ours.reward(flows=flows, windows=windows).similarity)
    _, z_flow = encoders.encode_flow(prepare_flow(flows, encoders.input_size))
    _, z_music = encoders.encode_music(windows)
    np.testing.assert_allclose(similarity, reference.cosine(z_flow, z_music), atol=TOLERANCE)  # normalise-then-dot


def test_reward_on_frame_pairs_equals_post_reward(client, server):
    rng = np.random.default_rng(4)
    frames = rng.integers(0, 256, (2, 2, 32, 48, 3), dtype=np.uint8)
    windows = rng.standard_normal((2, W, 35)).astype(np.float32)
    inputs = [_input("frames_a", frames[:, 0], True), _input("frames_b", frames[:, 1], False), _input("windows", windows, True)]
    similarity = client.infer("reward", inputs, outputs=_outputs(False, "similarity")).as_numpy("similarity")
    with RewardClient(server.url) as ours:
        np.testing.assert_array_equal(similarity, ours.reward(frames=frames, windows=windows).similarity)


def test_fp16_floats_are_taken_as_float32_and_int64_is_refused_naming_the_tensor(client, encoders):
    flow = np.random.default_rng(5).standard_normal((2, 2, encoders.input_size, encoders.input_size)).astype(np.float16)
    result = client.infer("flow_encoder", [_input("flow", flow, True)], outputs=_outputs(True, "z_flow"))
    np.testing.assert_allclose(result.as_numpy("z_flow"), encoders.encode_flow(flow.astype(np.float32))[1], atol=TOLERANCE)
    with pytest.raises(InferenceServerException) as refused:
        client.infer("flow_encoder", [_input("flow", flow.astype(np.int64), True)])
    assert refused.value.status() == "400" and "input 'flow' must have datatype FP32" in refused.value.message()


# --- refusals -----------------------------------------------------------------------------


def _refused(client, model: str, inputs, outputs=None) -> InferenceServerException:
    with pytest.raises(InferenceServerException) as refused:
        client.infer(model, inputs, outputs=outputs)
    return refused.value


def test_client_errors_through_tritonclient(client, encoders):
    s = encoders.input_size
    good = np.zeros((1, 2, s, s), np.float32)
    cases = [
        (("nope", [_input("flow", good, True)]), "404", "unknown model 'nope'"),
        (("flow_encoder", [_input("flows", good, True)]), "400", "model 'flow_encoder' has no input 'flows'"),
        (("flow_encoder", [_input("flow", np.zeros((1, 2, s, s + 1), np.float32), True)]), "400", f"input 'flow' must have shape [-1, 2, {s}, {s}]"),
        (("flow_encoder", [_input("flow", good, True)], _outputs(True, "z")), "400", "model 'flow_encoder' has no output 'z'"),
        (("reward", [_input("flows", np.zeros((2, 2, 16, 16), np.float32), True), _input("windows", np.zeros((3, W, 35), np.float32), True)]), "400", "flows has 2, windows has 3"),
        (("reward", [_input("flows", np.zeros((1, 2, 16, 16), np.float32), True)]), "400", "model 'reward' needs input 'windows'"),
        (("music_encoder", [_input("windows", np.full((1, W, 35), np.nan, np.float32), False)]), "400", "NaN or Inf"),
        (("music_encoder", [_input("windows", np.zeros((0, W, 35), np.float32), True)]), "400", "holds no items"),
    ]
    for args, status, message in cases:
        error = _refused(client, *args)
        assert error.status() == status and message in error.message(), (args[0], error)


def _post(server, path: str, header: dict, blobs: bytes = b"", **headers: str) -> httpx.Response:
    body = json.dumps(header).encode()
    extra = {"Inference-Header-Content-Length": str(len(body))} if blobs else {}
    return httpx.post(f"{server.url}{path}", content=body + blobs, headers={"Content-Type": "application/octet-stream" if blobs else "application/json", **extra, **headers})


def _flow_input(shape: list[int], **fields) -> dict:
    return {"name": "flow", "datatype": "FP32", "shape": shape, **fields}


def test_malformed_requests_are_4xx_with_a_message_never_500(server, encoders):
    s = encoders.input_size
    infer = "/v2/models/flow_encoder/infer"
    blob = np.zeros((1, 2, s, s), np.float32).tobytes()
    cases = {
        "byte size mismatch": (_post(server, infer, {"inputs": [_flow_input([1, 2, s, s], parameters={"binary_data_size": len(blob) - 4})]}, blob), 400, "needs"),
        "blob past the body": (_post(server, infer, {"inputs": [_flow_input([2, 2, s, s], parameters={"binary_data_size": 2 * len(blob)})]}, blob), 400, "goes past"),
        "huge declared shape": (_post(server, infer, {"inputs": [_flow_input([10**15, 2, s, s], parameters={"binary_data_size": len(blob)})]}, blob), 400, "needs"),
        "huge shape with JSON data": (_post(server, infer, {"inputs": [_flow_input([10**12, 10**12], data=[0.0])]}), 400, "needs 1000000000000000000000000"),
        "negative dim": (_post(server, infer, {"inputs": [_flow_input([-1, 2, s, s], data=[])]}), 400, "non-negative integers"),
        "unserved datatype": (_post(server, infer, {"inputs": [{"name": "flow", "datatype": "BYTES", "shape": [1], "data": ["a"]}]}), 400, "'BYTES' is not served"),
        "data of strings": (_post(server, infer, {"inputs": [_flow_input([1], data=["a"])]}), 400, "not an array of FP32"),
        "UINT8 out of range": (_post(server, "/v2/models/reward/infer", {"inputs": [{"name": "frames_a", "datatype": "UINT8", "shape": [1], "data": [300]}]}), 400, "outside UINT8's range"),
        "large JSON refused in the worker process": (_post(server, infer, {"inputs": [_flow_input([1], data=[0.5] * 20_000)]}), 400, "data holds 20000 values"),
        "not JSON": (httpx.post(f"{server.url}{infer}", content=b"{nope"), 400, "not valid JSON"),
        "nested too deep": (httpx.post(f"{server.url}{infer}", content=b"[" * 100_000 + b"]" * 100_000), 400, "not valid JSON"),
        "header longer than the body": (httpx.post(f"{server.url}{infer}", content=b"{}", headers={"Inference-Header-Content-Length": "99"}), 400, "body has 2 bytes"),
        "header length not a number": (httpx.post(f"{server.url}{infer}", content=b"{}", headers={"Inference-Header-Content-Length": "x"}), 400, "must be a byte count"),
        "trailing bytes": (_post(server, infer, {"inputs": [_flow_input([1, 2, s, s], parameters={"binary_data_size": len(blob)})]}, blob + b"xx"), 400, "add up to"),
        "no inputs": (_post(server, infer, {"inputs": []}), 400, "needs inputs"),
        "compressed": (_post(server, infer, {"inputs": []}, **{"Content-Encoding": "gzip"}), 400, "Content-Encoding 'gzip'"),
        "over the body limit": (httpx.post(f"{server.url}{infer}", content=b" " * (BODY_LIMIT + 1)), 413, "over the limit"),
        "unknown version": (_post(server, "/v2/models/flow_encoder/versions/7/infer", {"inputs": []}), 404, "no version '7'"),
        "unknown route": (httpx.get(f"{server.url}/v2/models/flow_encoder/nothing"), 404, "Not Found"),
    }
    for case, (response, status, message) in cases.items():
        assert response.status_code == status, (case, response.text)
        assert message in response.json()["error"], (case, response.text)
    assert _metric(server.url, "flowdance_request_failures_total", status="500") == 0


def test_binary_wire_format_header_length_and_offsets(server, encoders):
    """The binary tensor data extension byte by byte: JSON header, then each binary output's bytes
    in the order of the outputs, at offsets given by the header's binary_data_size."""
    s = encoders.input_size
    flow = np.random.default_rng(6).standard_normal((2, 2, s, s)).astype(np.float32)
    header = {
        "id": "wire",
        "inputs": [_flow_input([2, 2, s, s], parameters={"binary_data_size": flow.nbytes})],
        "outputs": [{"name": "z_flow", "parameters": {"binary_data": True}}, {"name": "h_flow", "parameters": {"binary_data": False}}],
    }
    response = _post(server, "/v2/models/flow_encoder/infer", header, flow.tobytes())
    assert response.status_code == 200, response.text
    length = int(response.headers["Inference-Header-Content-Length"])
    answer = json.loads(response.content[:length])
    z_entry, h_entry = answer["outputs"]
    assert answer["model_name"] == "flow_encoder" and answer["id"] == "wire"
    assert z_entry == {"name": "z_flow", "datatype": "FP32", "shape": [2, encoders.info.embed_dim], "parameters": {"binary_data_size": 2 * encoders.info.embed_dim * 4}}
    blob = response.content[length:]
    assert len(blob) == z_entry["parameters"]["binary_data_size"]
    h, z = encoders.encode_flow(flow)
    np.testing.assert_allclose(np.array(struct.unpack(f"<{z.size}f", blob)).reshape(z.shape), z, atol=TOLERANCE)
    np.testing.assert_allclose(np.array(h_entry["data"]).reshape(h.shape), h, atol=TOLERANCE)
    # All-JSON answers carry no header length.
    plain = _post(server, "/v2/models/flow_encoder/infer", {"inputs": [_flow_input([2, 2, s, s], data=flow.tolist())], "outputs": [{"name": "z_flow"}]})
    assert plain.status_code == 200 and "inference-header-content-length" not in plain.headers
    np.testing.assert_allclose(np.array(plain.json()["outputs"][0]["data"]).reshape(z.shape), z, atol=TOLERANCE)


def test_a_busy_door_refuses_infer_with_503_and_retry_after_before_reading_it(app, server):
    admission = app.state.service.admission
    saved = admission.in_flight, admission.row_seconds
    admission.in_flight, admission.row_seconds = admission.max_rows, 1.0
    try:
        response = httpx.post(f"{server.url}/v2/models/music_encoder/versions/1/infer", content=b"not even JSON")
        metadata = httpx.get(f"{server.url}/v2/models/music_encoder")
    finally:
        admission.in_flight, admission.row_seconds = saved
    assert response.status_code == 503 and response.headers["retry-after"] == "1" and "busy" in response.json()["error"]
    assert metadata.status_code == 200  # only the infer POSTs are guarded


def test_not_ready_is_503_with_retry_after_but_live_stays_200(app, server, client):
    readiness = app.state.readiness
    detail = readiness.detail
    readiness.set_failed("a test says so")
    try:
        ready, model_ready = httpx.get(f"{server.url}/v2/health/ready"), httpx.get(f"{server.url}/v2/models/reward/ready")
        infer = _post(server, "/v2/models/music_encoder/infer", {"inputs": []})
        live = client.is_server_live()
    finally:
        readiness.set_ready(detail)
    assert live and client.is_server_ready()
    for response in (ready, model_ready, infer):
        assert response.status_code == 503 and response.headers["retry-after"] == "1" and "not ready" in response.json()["error"], response.text


def test_auth_covers_v2_but_liveness(model_dir):
    with ServerThread(create_app(settings_for(model_dir, api_key="k"))) as running:
        assert httpx.get(f"{running.url}/v2/health/live").status_code == 200
        refused = httpx.get(f"{running.url}/v2")
        assert refused.status_code == 401 and "Authorization" in refused.json()["error"]
        with triton.InferenceServerClient(running.url.removeprefix("http://")) as oip_client:
            assert oip_client.get_server_metadata(headers={"Authorization": "Bearer k"})["name"] == "flowdance-reward"
