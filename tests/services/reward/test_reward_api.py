"""The reward service over real HTTP (uvicorn on loopback) with a real exported ONNX model."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest

from dance.flow import get_backend
from dance.music import music_features
from dance.reward.preprocess import prepare_flow
from dance.reward.runtime import OnnxEncoders
from dance.reward.windows import music_windows
from flowdance_client import RewardClient, ServiceError, codec
from flowdance_client.proto import common_pb2, reward_pb2
from services.common.server import ServerThread
from services.reward.app import create_app
from tests.services.reward.support import BODY_LIMIT, metric, ready_server, settings_for

TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def server(model_dir):
    with ready_server(settings_for(model_dir)) as running:
        yield running


@pytest.fixture(scope="module")
def track(server, wav):
    with RewardClient(server.url) as client:
        return client.register_track(wav)


def expected_from_frames(reference, frames: np.ndarray, windows: np.ndarray) -> np.ndarray:
    flow = get_backend("dis").estimate(frames[:, 0], frames[:, 1])
    _, z_flow = reference.encode_flow(prepare_flow(flow, reference.size))
    _, z_music = reference.encode_music(windows)
    return reference.cosine(z_flow, z_music)


@pytest.mark.parametrize("protocol", ["protobuf", "json"])
def test_frames_with_windows_equal_onnxruntime_on_dis_flow(server, reference, protocol):
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (5, 2, 48, 64, 3), dtype=np.uint8)
    windows = rng.standard_normal((5, 2 * reference.window + 1, 35)).astype(np.float32)
    with RewardClient(server.url, protocol=protocol) as client:
        result = client.reward(frames=frames, windows=windows, return_embeddings=True)
    assert result.similarity.dtype == np.float32 and result.similarity.shape == (5,)
    np.testing.assert_allclose(result.similarity, expected_from_frames(reference, frames, windows), atol=TOLERANCE)
    h_music, z_music = reference.encode_music(windows)
    np.testing.assert_allclose(result.z_music, z_music, atol=TOLERANCE)
    np.testing.assert_allclose(result.h_music, h_music, atol=TOLERANCE)
    assert result.z_flow.shape == result.h_flow.shape == (5, 512)


@pytest.mark.parametrize("height,width", [(30, 40), (100, 72)])
def test_flows_of_any_size_are_resized_and_match(server, reference, height, width):
    rng = np.random.default_rng(height)
    flows = (rng.standard_normal((3, 2, height, width)) * 3).astype(np.float32)
    windows = rng.standard_normal((3, 2 * reference.window + 1, 35)).astype(np.float32)
    with RewardClient(server.url) as client:
        result = client.reward(flows=flows, windows=windows)
    h_flow, z_flow = reference.encode_flow(prepare_flow(flows, reference.size))
    _, z_music = reference.encode_music(windows)
    np.testing.assert_allclose(result.similarity, reference.cosine(z_flow, z_music), atol=TOLERANCE)


def test_registered_track_gives_its_features_embeddings_and_track_rewards(server, reference, track, wav):
    features = music_features(wav)
    assert track.frames == len(features.features) == 3 * 60 + 1  # T = len(y) // 512 + 1
    assert track.bpm == pytest.approx(features.bpm) and track.fps == 60.0
    np.testing.assert_array_equal(track.beats, features.beats)
    np.testing.assert_array_equal(track.peaks, features.peaks)

    all_frames = np.arange(track.frames)
    h_all, z_all = reference.encode_music(music_windows(features.features, all_frames, reference.window))
    with RewardClient(server.url) as client:
        embeddings = client.track_embeddings(track.track_id)
        assert client.track_info(track.track_id).frames == track.frames
        np.testing.assert_allclose(embeddings, h_all, atol=TOLERANCE)

        rng = np.random.default_rng(2)
        frames_at = np.array([0, 1, 90, track.frames - 1])
        flows = (rng.standard_normal((4, 2, 40, 40)) * 2).astype(np.float32)
        result = client.reward(flows=flows, track_ids=[track.track_id] * 4, track_frames=frames_at, return_embeddings=True)
        # The same steps, with the windows sent explicitly instead of the track reference.
        windows = music_windows(features.features, frames_at, reference.window)
        by_window = client.reward(flows=flows, windows=windows)
    _, z_flow = reference.encode_flow(prepare_flow(flows, reference.size))
    np.testing.assert_allclose(result.similarity, reference.cosine(z_flow, z_all[frames_at]), atol=TOLERANCE)
    np.testing.assert_allclose(result.h_music, h_all[frames_at], atol=TOLERANCE)
    np.testing.assert_allclose(by_window.similarity, result.similarity, atol=TOLERANCE)


def test_registering_the_same_audio_twice_gives_the_same_track_without_recomputing(server, track, wav):
    before = metric(server.url, "flowdance_items_total", model="music_encoder")
    with RewardClient(server.url, protocol="json") as client:
        again = client.register_track(wav)
    assert again.track_id == track.track_id
    assert metric(server.url, "flowdance_items_total", model="music_encoder") == before


def test_raw_audio_upload_with_audio_content_type(server, track, wav):
    response = httpx.post(f"{server.url}/tracks", params={"filename": wav.name}, content=wav.read_bytes(), headers={"Content-Type": "audio/wav"})
    assert response.status_code == 200, response.text
    assert response.json()["track_id"] == track.track_id


def test_32_concurrent_clients_get_their_own_results_in_merged_batches(server, reference):
    rng = np.random.default_rng(3)
    n_clients = 32
    sizes = rng.integers(1, 4, n_clients)
    inputs = [((rng.standard_normal((k, 2, 32, 32)) * 2).astype(np.float32), rng.standard_normal((k, 2 * reference.window + 1, 35)).astype(np.float32)) for k in sizes]
    # Every fourth client sends a NaN flow: it must fail alone, not take its batch mates with it.
    bad = set(range(0, n_clients, 4))
    for i in bad:
        inputs[i][0][0, 0, 0, 0] = np.nan
    results: dict[int, object] = {}
    barrier = threading.Barrier(n_clients)
    executions_before = metric(server.url, "flowdance_batch_executions_total", model="flow_encoder")

    def one(i: int) -> None:
        with RewardClient(server.url, retries=0) as client:
            barrier.wait()
            try:
                results[i] = client.reward(flows=inputs[i][0], windows=inputs[i][1]).similarity
            except ServiceError as exc:
                results[i] = exc

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n_clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()

    executions = metric(server.url, "flowdance_batch_executions_total", model="flow_encoder") - executions_before
    good = [i for i in range(n_clients) if i not in bad]
    assert 1 <= executions < len(good), f"{executions} executions for {len(good)} requests: no merging"
    for i in bad:
        assert isinstance(results[i], ServiceError) and results[i].status == 422 and "NaN" in str(results[i])
    for i in good:
        _, z_flow = reference.encode_flow(prepare_flow(inputs[i][0], reference.size))
        _, z_music = reference.encode_music(inputs[i][1])
        np.testing.assert_allclose(results[i], reference.cosine(z_flow, z_music), atol=TOLERANCE)


def _tensor(array: np.ndarray) -> dict:
    return codec.tensor_to_json(array)


W = 121  # 2w+1 of the small config


def _good() -> dict:
    rng = np.random.default_rng(0)
    return {"flows": _tensor(rng.standard_normal((2, 2, 16, 16)).astype(np.float32)), "windows": _tensor(np.zeros((2, W, 35), np.float32))}


def _frames(n: int, h: int, w: int, dtype=np.uint8) -> dict:
    return _tensor(np.zeros((n, h, w, 3), dtype))


ERROR_CASES = {
    "frames not uint8": ({"frames_a": _frames(2, 16, 16, np.float32), "frames_b": _frames(2, 16, 16, np.float32), "windows": _good()["windows"]}, 422, "must be uint8"),
    "frames of a pair differ in size": ({"frames_a": _frames(2, 16, 16), "frames_b": _frames(2, 16, 24), "windows": _good()["windows"]}, 422, "differ in size"),
    "frames without their pair": ({"frames_a": _frames(2, 16, 16), "windows": _good()["windows"]}, 422, "both frames_a and frames_b"),
    "window of the wrong length": ({"flows": _good()["flows"], "windows": _tensor(np.zeros((2, 100, 35), np.float32))}, 422, "windows must have shape (N, 121, 35)"),
    "flow with three channels": ({"flows": _tensor(np.zeros((2, 3, 16, 16), np.float32)), "windows": _good()["windows"]}, 422, "flows must have shape (N, 2, H, W)"),
    "flow as integers": ({"flows": _tensor(np.zeros((2, 2, 16, 16), np.int64)), "windows": _good()["windows"]}, 422, "must be float16, float32 or float64"),
    "Inf in the windows": ({"flows": _good()["flows"], "windows": _tensor(np.full((2, W, 35), np.inf, np.float32))}, 422, "NaN or Inf"),
    "mismatched N": ({"flows": _good()["flows"], "windows": _tensor(np.zeros((3, W, 35), np.float32))}, 422, "flows has 2, windows has 3"),
    "two motion inputs": ({**_good(), "frames_a": _frames(2, 16, 16), "frames_b": _frames(2, 16, 16)}, 422, "exactly one motion input"),
    "no music input": ({"flows": _good()["flows"]}, 422, "exactly one music input"),
    "unknown track": ({"flows": _good()["flows"], "track_ids": ["nope", "nope"], "track_frames": [0, 1]}, 404, "unknown track_id 'nope'"),
    "track frames missing": ({"flows": _good()["flows"], "track_ids": ["nope", "nope"]}, 422, "needs both track_ids and track_frames"),
    "wrong byte count": ({"flows": {"dtype": "float32", "shape": [2, 2, 16, 16], "b64": "AAAA"}, "windows": _good()["windows"]}, 422, "has 3 bytes of data"),
    "unknown dtype": ({"flows": {"dtype": "complex64", "shape": [1], "data": [0]}, "windows": _good()["windows"]}, 422, "flows.dtype must be one of"),
    "unknown field": ({**_good(), "speed": 3}, 422, "unknown field(s) speed"),
    "empty batch": ({"flows": _tensor(np.zeros((0, 2, 16, 16), np.float32)), "windows": _tensor(np.zeros((0, W, 35), np.float32))}, 422, "holds no items"),
}


def _assert_still_serving(url: str) -> None:
    response = httpx.post(f"{url}/reward", json=_good())
    assert response.status_code == 200, response.text
    assert len(response.json()["similarity"]["data"]) == 2


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_bad_json_requests_get_their_status_and_a_message_saying_what_is_wrong(server, case):
    body, status, message = ERROR_CASES[case]
    response = httpx.post(f"{server.url}/reward", content=json.dumps(body), headers={"Content-Type": "application/json"})
    assert response.status_code == status, response.text
    error = response.json()
    assert error["status"] == status and message in error["message"], error
    _assert_still_serving(server.url)


def test_bad_protobuf_request_gets_a_protobuf_error(server):
    request = reward_pb2.RewardRequest()
    codec.tensor_to_proto(np.zeros((2, 2, 16, 16), np.float32), request.flows)
    codec.tensor_to_proto(np.zeros((2, 7, 35), np.float32), request.windows)
    response = httpx.post(f"{server.url}/reward", content=request.SerializeToString(), headers={"Content-Type": codec.PROTOBUF})
    assert response.status_code == 422 and response.headers["content-type"] == codec.PROTOBUF
    error = common_pb2.Error.FromString(response.content)
    assert error.status == 422 and "windows must have shape (N, 121, 35)" in error.message


@pytest.mark.parametrize(
    "content,content_type,status,message",
    [
        (b"\xff\xfe not protobuf", codec.PROTOBUF, 400, "not a valid RewardRequest protobuf"),
        (b"{not json", codec.JSON, 400, "not valid JSON"),
        (b"[1, 2]", codec.JSON, 400, "must be an object"),
        (b"flows=1", "text/plain", 415, "unsupported Content-Type 'text/plain'"),
        (b"x" * (BODY_LIMIT + 1), codec.JSON, 413, "over the limit"),
    ],
)
def test_malformed_unsupported_or_oversized_bodies(server, content, content_type, status, message):
    response = httpx.post(f"{server.url}/reward", content=content, headers={"Content-Type": content_type})
    assert response.status_code == status
    body = response.content
    error = common_pb2.Error.FromString(body) if response.headers["content-type"] == codec.PROTOBUF else common_pb2.Error(**json.loads(body))
    assert error.status == status and message in error.message, error.message
    _assert_still_serving(server.url)


def test_track_errors_unknown_id_out_of_range_frame_and_corrupt_audio(server, track):
    missing = httpx.get(f"{server.url}/tracks/0123456789abcdef")
    assert missing.status_code == 404 and "unknown track_id" in missing.json()["message"]
    body = {"flows": _good()["flows"], "track_ids": [track.track_id] * 2, "track_frames": [0, track.frames]}
    out_of_range = httpx.post(f"{server.url}/reward", json=body)
    assert out_of_range.status_code == 422 and f"outside track {track.track_id}" in out_of_range.json()["message"]
    corrupt = httpx.post(f"{server.url}/tracks", params={"filename": "song.wav"}, content=b"RIFF\x00\x00garbage" * 50, headers={"Content-Type": "audio/wav"})
    assert corrupt.status_code == 422 and "cannot read the uploaded audio 'song.wav'" in corrupt.json()["message"]
    # The reason is the decoder's, without the repr of the buffer it was handed.
    assert "object at 0x" not in corrupt.json()["message"]
    _assert_still_serving(server.url)


def test_no_client_error_was_answered_500(server):
    assert metric(server.url, "flowdance_request_failures_total", endpoint="/reward", status="500") == 0
    assert metric(server.url, "flowdance_request_failures_total", endpoint="/reward", status="422") > 0


def test_openapi_documents_the_json_form(server):
    spec = httpx.get(f"{server.url}/openapi.json").json()
    body = spec["paths"]["/reward"]["post"]["requestBody"]["content"]
    assert set(body) == {codec.JSON, codec.PROTOBUF}
    schemas = spec["components"]["schemas"]
    assert body[codec.JSON]["schema"]["$ref"] == "#/components/schemas/RewardRequest"
    request = schemas["RewardRequest"]["properties"]
    assert request["flows"]["$ref"] == "#/components/schemas/Tensor"
    assert request["track_ids"] == {"type": "array", "items": {"type": "string"}}
    assert set(schemas["Tensor"]["properties"]) == {"dtype", "shape", "data", "b64"}


class GatedEncoders(OnnxEncoders):
    """The real encoders, whose first flow execution (the warm-up) waits for the test's go."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.gate = threading.Event()

    def encode_flow(self, flow):
        self.gate.wait(30)
        return super().encode_flow(flow)


def test_readyz_says_not_ready_until_warm_up_finishes(model_dir):
    encoders = GatedEncoders(model_dir, intra_op_threads=1)
    with ServerThread(create_app(settings_for(model_dir), encoders)) as running:
        assert httpx.get(f"{running.url}/healthz").status_code == 200
        not_ready = httpx.get(f"{running.url}/readyz")
        assert not_ready.status_code == 503 and not_ready.json() == {"status": "warming up", "ready": False, "detail": ""}
        early = httpx.post(f"{running.url}/reward", json=_good())
        assert early.status_code == 503 and early.headers["retry-after"] == "1" and "not ready" in early.json()["message"]
        encoders.gate.set()
        with RewardClient(running.url) as client:
            client.wait_ready(30)
        ready = httpx.get(f"{running.url}/readyz").json()
        assert ready["ready"] and ready["status"] == "ready" and "model small" in ready["detail"]
        _assert_still_serving(running.url)


class HeldEncoders(OnnxEncoders):
    """The real encoders whose flow executions wait while ``hold`` is clear."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.hold = threading.Event()
        self.hold.set()

    def encode_flow(self, flow):
        self.hold.wait(30)
        return super().encode_flow(flow)


def wait_for_metric(url: str, name: str, value: float, timeout: float = 30.0, **labels: str) -> None:
    deadline = time.monotonic() + timeout
    while metric(url, name, **labels) != value:
        assert time.monotonic() < deadline, f"{name}{labels} never reached {value}"
        time.sleep(0.02)


def test_requests_beyond_the_admitted_rows_get_503_with_retry_after_at_the_door_and_it_recovers(model_dir):
    encoders = HeldEncoders(model_dir, intra_op_threads=1)
    settings = settings_for(model_dir, max_batch=2, queue_size=2, max_wait_ms=0.0, retry_after_s=2)
    with ServerThread(create_app(settings, encoders)) as running:
        with RewardClient(running.url) as client:
            client.wait_ready(30)
        # One request served first, so the door knows how long a row takes.
        assert httpx.post(f"{running.url}/reward", json=_good(), timeout=30).status_code == 200
        encoders.hold.clear()
        first: dict[str, int] = {}
        blocker = threading.Thread(target=lambda: first.update(status=httpx.post(f"{running.url}/reward", json=_good(), timeout=30).status_code))
        blocker.start()
        wait_for_metric(running.url, "flowdance_admitted_items", 2, model="reward")
        refused = [httpx.post(f"{running.url}/reward", json=_good(), timeout=30) for _ in range(5)]
        # A body that decoding would answer 400 gets the 503 too: the door does not read bodies.
        refused.append(httpx.post(f"{running.url}/reward", content=b"\xff not protobuf", headers={"Content-Type": codec.PROTOBUF}, timeout=30))
        for response in refused:
            assert response.status_code == 503 and response.headers["retry-after"] == "2"
            # The finer hint: when the 2 admitted rows drain, at the rate the first request had,
            # at least 20 ms and never later than Retry-After.
            assert 20 <= int(response.headers["retry-after-ms"]) <= 2000
            media = codec.media_type(response.headers["content-type"])
            assert "reward queue is full (2 rows admitted, limit 2" in codec.decode(response.content, common_pb2.Error, media)["message"]
        # Refused before any work: nothing but the first request's rows reached an encoder.
        assert metric(running.url, "flowdance_queue_rejections_total", model="reward") == 6
        assert metric(running.url, "flowdance_pending_items", model="music_encoder") == 0
        encoders.hold.set()
        blocker.join()
        assert first["status"] == 200
        _assert_still_serving(running.url)
        assert metric(running.url, "flowdance_admitted_items", model="reward") == 0


def test_a_refused_client_that_asked_for_a_ticket_gets_in_before_later_arrivals(model_dir):
    encoders = HeldEncoders(model_dir, intra_op_threads=1)
    # A grace far longer than the test, so that the ticket outlives a slow machine's pauses.
    settings = settings_for(model_dir, max_batch=2, queue_size=2, max_wait_ms=0.0, ticket_grace_ms=60_000.0)
    with ServerThread(create_app(settings, encoders)) as running:
        with RewardClient(running.url) as client:
            client.wait_ready(30)

        def post(ticket: str | None = None) -> httpx.Response:
            return httpx.post(f"{running.url}/reward", json=_good(), headers={"Retry-Ticket": ticket} if ticket else {}, timeout=30)

        assert post().status_code == 200  # the door learns how long a row takes
        encoders.hold.clear()
        blocker = threading.Thread(target=post)
        blocker.start()
        wait_for_metric(running.url, "flowdance_admitted_items", 2, model="reward")  # a request is 2 rows
        asked = post("ask")
        due = time.monotonic() + int(asked.headers["retry-after-ms"]) / 1000
        assert asked.status_code == 503 and asked.headers["retry-ticket"].isdigit()
        assert 20 <= int(asked.headers["retry-after-ms"]) <= 1000
        plain = post()
        assert plain.status_code == 503 and "retry-ticket" not in plain.headers  # asked for none
        encoders.hold.set()
        blocker.join()
        wait_for_metric(running.url, "flowdance_admitted_items", 0, model="reward")
        time.sleep(max(due - time.monotonic(), 0.0))
        # Nothing in flight, but the ticket, due back, holds its rows: a later arrival is refused ...
        later = post()
        assert later.status_code == 503
        assert "2 held for clients refused before" in later.json()["message"]
        # ... and the ticket holder gets in; its ticket spent, the door is open again.
        assert post(asked.headers["retry-ticket"]).status_code == 200
        assert post().status_code == 200
        _assert_still_serving(running.url)


def test_api_key_guards_every_endpoint_but_the_probes(model_dir):
    with ServerThread(create_app(settings_for(model_dir, api_key="s3cret"))) as running:
        assert httpx.get(f"{running.url}/healthz").status_code == 200
        with RewardClient(running.url, api_key="s3cret") as client:
            client.wait_ready(30)
        # Load balancers and Kubernetes probes send no credentials.
        assert httpx.get(f"{running.url}/readyz").status_code == 200
        for method, path in (("GET", "/metrics"), ("GET", "/model"), ("POST", "/reward"), ("POST", "/streams"), ("GET", "/tracks/x"), ("GET", "/openapi.json")):
            response = httpx.request(method, f"{running.url}{path}")
            assert response.status_code == 401 and response.headers["www-authenticate"] == "Bearer", path
            assert "Authorization" in response.json()["message"]
        wrong = httpx.get(f"{running.url}/metrics", headers={"Authorization": "Bearer guess"})
        assert wrong.status_code == 401 and "wrong API key" in wrong.json()["message"]
        # /docs gets an Authorize button: the bearer scheme on every operation but the open ones.
        schema = httpx.get(f"{running.url}/openapi.json", headers={"Authorization": "Bearer s3cret"}).json()
        assert schema["components"]["securitySchemes"]["bearerAuth"] == {"type": "http", "scheme": "bearer", "description": "the service's API key"}
        assert schema["security"] == [{"bearerAuth": []}]
        assert schema["paths"]["/healthz"]["get"]["security"] == [] and schema["paths"]["/readyz"]["get"]["security"] == []
        assert "security" not in schema["paths"]["/reward"]["post"]
        with RewardClient(running.url, api_key="s3cret") as client:
            client.wait_ready(30)
            result = client.reward(flows=np.zeros((1, 2, 8, 8), np.float32), windows=np.zeros((1, W, 35), np.float32))
        assert result.similarity.shape == (1,)
        with RewardClient(running.url, api_key="guess") as client, pytest.raises(ServiceError, match="wrong API key"):
            client.wait_ready(5)  # the probe is open, so the key is checked right after it
    with ServerThread(create_app(settings_for(model_dir, api_key="s3cret", open_probes=False))) as closed:
        assert httpx.get(f"{closed.url}/readyz").status_code == 401
        assert httpx.get(f"{closed.url}/healthz").status_code == 200
