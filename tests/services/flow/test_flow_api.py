"""The flow service over real HTTP, and the reward service using it through FLOWDANCE_FLOW_URL."""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest

from dance.flow import get_backend
from dance.reward.preprocess import prepare_flow
from flowdance_client import FlowClient, RewardClient, ServiceError, codec
from flowdance_client.proto import common_pb2, flow_pb2
from services.common.server import ServerThread
from services.flow.app import create_app
from services.flow.settings import FlowSettings
from services.reward.app import create_app as create_reward_app
from services.reward.settings import RewardSettings


@pytest.fixture(scope="module")
def flow_server():
    settings = FlowSettings(max_batch=8, max_wait_ms=30.0, max_body_bytes=2**20, log_level="warning")
    with ServerThread(create_app(settings)) as running:
        with FlowClient(running.url) as client:
            client.wait_ready(30)
        yield running


def flow_requests(url: str) -> float:
    line = 'flowdance_requests_total{endpoint="/flow",method="POST",status="200"} '
    text = httpx.get(f"{url}/metrics").text
    return next((float(row[len(line):]) for row in text.splitlines() if row.startswith(line)), 0.0)


def pairs(seed: int, n: int, height: int = 40, width: int = 56) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, (n, height, width, 3), dtype=np.uint8)
    # The later frame is the earlier one moved 3 px right (wrapping), so the flow is not trivial.
    return a, np.roll(a, 3, axis=2)


@pytest.mark.parametrize("protocol", ["protobuf", "json"])
def test_flow_equals_dis_in_process(flow_server, protocol):
    a, b = pairs(0, 3)
    with FlowClient(flow_server.url, protocol=protocol) as client:
        flow = client.flow(a, b)
    assert flow.dtype == np.float32 and flow.shape == (3, 2, 40, 56)
    np.testing.assert_allclose(flow, get_backend("dis").estimate(a, b), atol=1e-6)


def test_float16_answer_is_the_rounded_float32_flow(flow_server):
    a, b = pairs(1, 2)
    with FlowClient(flow_server.url) as client:
        half = client.flow(a, b, dtype="float16")
    assert half.dtype == np.float16
    np.testing.assert_array_equal(half, get_backend("dis").estimate(a, b).astype(np.float16))


def test_concurrent_requests_of_two_frame_sizes_are_batched_by_size(flow_server):
    inputs = [pairs(10 + i, 2, *((40, 56) if i % 2 else (32, 32))) for i in range(8)]
    results: dict[int, np.ndarray] = {}
    barrier = threading.Barrier(len(inputs))

    def one(i: int) -> None:
        with FlowClient(flow_server.url) as client:
            barrier.wait()
            results[i] = client.flow(*inputs[i])

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(inputs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, (a, b) in enumerate(inputs):
        # A fresh instance each: OpenCV's DIS answers differently for one size after another.
        np.testing.assert_allclose(results[i], get_backend("dis").estimate(a, b), atol=1e-6)


@pytest.mark.parametrize(
    "a_shape,b_shape,dtype,message",
    [
        ((2, 40, 56, 3), (2, 40, 48, 3), "float32", "frames_a is 40x56 but frames_b is 40x48"),
        ((2, 40, 56, 3), (3, 40, 56, 3), "float32", "frames_a has 2 frames but frames_b has 3"),
        ((2, 40, 56), (2, 40, 56), "float32", "must have shape (N, H, W, 3)"),
        ((2, 4, 4, 3), (2, 4, 4, 3), "float32", "too small"),
        ((2, 40, 56, 3), (2, 40, 56, 3), "int8", "dtype must be one of float32, float16"),
    ],
)
def test_bad_pairs_get_422_and_the_service_keeps_serving(flow_server, a_shape, b_shape, dtype, message):
    request = flow_pb2.FlowRequest(dtype=dtype)
    codec.tensor_to_proto(np.zeros(a_shape, np.uint8), request.frames_a)
    codec.tensor_to_proto(np.zeros(b_shape, np.uint8), request.frames_b)
    response = httpx.post(f"{flow_server.url}/flow", content=request.SerializeToString(), headers={"Content-Type": codec.PROTOBUF})
    assert response.status_code == 422
    assert message in codec.decode(response.content, common_pb2.Error, codec.PROTOBUF)["message"]
    with FlowClient(flow_server.url) as client:
        assert client.flow(*pairs(2, 1)).shape == (1, 2, 40, 56)


def test_flow_metrics_and_health(flow_server):
    assert httpx.get(f"{flow_server.url}/healthz").json()["status"] == "alive"
    assert "flow backend dis" in httpx.get(f"{flow_server.url}/readyz").json()["detail"]
    text = httpx.get(f"{flow_server.url}/metrics").text
    assert 'flowdance_batch_executions_total{model="flow"}' in text
    assert 'flowdance_requests_total{endpoint="/flow",method="POST",status="200"}' in text


def test_reward_service_turns_frames_into_flow_through_the_flow_service(flow_server, model_dir, reference):
    settings = RewardSettings(model_dir=model_dir, flow_url=flow_server.url, flow_backend="raft", ort_intra_op_threads=1, log_level="warning")
    served_before = flow_requests(flow_server.url)
    rng = np.random.default_rng(5)
    a, b = pairs(3, 4)
    windows = rng.standard_normal((4, 2 * reference.window + 1, 35)).astype(np.float32)
    # RAFT without weights cannot be built: answering at all shows that the in-process flow is not
    # built when flow_url is set.
    with ServerThread(create_reward_app(settings)) as running, RewardClient(running.url) as client:
        client.wait_ready(30)
        result = client.reward(frames=np.stack([a, b], axis=1), windows=windows)
    _, z_flow = reference.encode_flow(prepare_flow(get_backend("dis").estimate(a, b), reference.size))
    _, z_music = reference.encode_music(windows)
    np.testing.assert_allclose(result.similarity, reference.cosine(z_flow, z_music), atol=1e-5)
    assert flow_requests(flow_server.url) == served_before + 1


def test_a_flow_service_outage_is_503_with_retry_after_and_readyz_says_not_ready_until_it_is_back(model_dir):
    flow = ServerThread(create_app(FlowSettings(log_level="warning"))).start()
    port = flow.port
    frames = np.stack(pairs(6, 1, 32, 32), axis=1)
    windows = np.zeros((1, 121, 35), np.float32)
    settings = RewardSettings(model_dir=model_dir, flow_url=flow.url, flow_check_s=0.1, ort_intra_op_threads=1, log_level="warning")
    try:
        with ServerThread(create_reward_app(settings)) as running, RewardClient(running.url, retries=0) as client:
            client.wait_ready(30)
            flow.stop()
            with pytest.raises(ServiceError) as failure:
                client.reward(frames=frames, windows=windows)
            assert failure.value.status == 503 and f"flow service {flow.url}" in str(failure.value) or f"flow service at {flow.url}" in str(failure.value)
            deadline = time.monotonic() + 10
            while httpx.get(f"{running.url}/readyz").status_code == 200 and time.monotonic() < deadline:
                time.sleep(0.05)
            readyz = httpx.get(f"{running.url}/readyz")
            assert readyz.status_code == 503 and readyz.json()["status"] == "degraded" and flow.url in readyz.json()["detail"]
            # Refused at once while the outage is known, with a Retry-After for the caller's client.
            started = time.monotonic()
            refused = httpx.post(f"{running.url}/reward", json={"frames_a": codec.tensor_to_json(frames[:, 0]), "frames_b": codec.tensor_to_json(frames[:, 1]), "windows": codec.tensor_to_json(windows)})
            assert refused.status_code == 503 and refused.headers["retry-after"] == "1" and time.monotonic() - started < 0.5
            # Flow input needs no flow service.
            assert client.reward(flows=np.zeros((1, 2, 16, 16), np.float32), windows=windows).similarity.shape == (1,)

            flow = ServerThread(create_app(FlowSettings(log_level="warning")), port=port).start()
            with RewardClient(running.url, retry_deadline_s=30) as patient:
                patient.wait_ready(30)
                served = patient.reward(frames=frames, windows=windows).similarity
            assert served.shape == (1,) and np.isfinite(served).all()
    finally:
        flow.stop()


def test_an_answer_does_not_depend_on_frame_sizes_other_clients_sent_before(flow_server):
    with FlowClient(flow_server.url) as client:
        client.flow(*pairs(21, 1, 32, 32))
        a, b = pairs(20, 2, 88, 72)  # a size larger than any this server has seen
        served = client.flow(a, b)
    np.testing.assert_allclose(served, get_backend("dis").estimate(a, b), atol=1e-6)
