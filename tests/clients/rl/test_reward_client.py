"""RewardClient against a real reward service on loopback: retries, readiness, errors."""

from __future__ import annotations

import re
import threading
import time

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from clients.rl.reward_client import RewardClient, ServiceError, ServiceUnavailable
from dance.reward import export
from dance.reward.preprocess import prepare_flow
from services.common.server import ServerThread
from services.reward.app import create_app
from services.reward.scorer import Scorer
from services.reward.settings import RewardSettings


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("model")
    assert export.main(["--config", "small", "--untrained", "--out", str(out)]) == 0
    return out


def expected(model_dir, flows: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """Cosine of the two encoders' z, run straight in onnxruntime."""
    flow = ort.InferenceSession(str(model_dir / "flow_encoder.onnx"), providers=["CPUExecutionProvider"])
    music = ort.InferenceSession(str(model_dir / "music_encoder.onnx"), providers=["CPUExecutionProvider"])
    z_f = flow.run(["z"], {"flow": prepare_flow(flows, 64)})[0]
    z_m = music.run(["z"], {"music": windows})[0]
    return (z_f * z_m).sum(1) / np.linalg.norm(z_f, axis=1) / np.linalg.norm(z_m, axis=1)


class SlowScorer(Scorer):
    """The real scorer with every flow execution held back, so a one-row queue overflows."""

    delay_s = 0.0

    def encode_flow(self, flow):
        threading.Event().wait(self.delay_s)
        return super().encode_flow(flow)


def inputs(seed: int):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((1, 2, 24, 24)) * 2).astype(np.float32), rng.standard_normal((1, 121, 35)).astype(np.float32)


def _wait_until_queue_full(url: str, timeout: float = 30.0) -> None:
    """The blocker is executing and the queued request waits: one pending row (queue_size=1)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = httpx.get(f"{url}/metrics").text
        if re.search(r'^flowdance_pending_items\{model="\w+"\} 1\.0$', text, flags=re.M):
            return
        time.sleep(0.02)
    raise AssertionError("the queue never filled up")


def test_client_retries_503_honouring_retry_after_and_gets_the_right_answer(model_dir):
    scorer = SlowScorer(model_dir, intra_op_threads=1)
    settings = RewardSettings(model_dir=model_dir, max_batch=1, queue_size=1, max_wait_ms=0.0, retry_after_s=2, log_level="warning")
    with ServerThread(create_app(settings, scorer)) as server:
        with RewardClient(server.url) as client:
            client.wait_ready(30)
        scorer.delay_s = 0.3
        results, elapsed = {}, {}
        barrier = threading.Barrier(3)

        def one(i: int) -> None:
            with RewardClient(server.url, retries=5) as client:
                barrier.wait()
                start = time.monotonic()
                results[i] = client.reward(flows=inputs(i)[0], windows=inputs(i)[1]).similarity
                elapsed[i] = time.monotonic() - start

        threads = [threading.Thread(target=one, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        with RewardClient(server.url, retries=0) as client:
            # No retries: the 503 reaches the caller.
            blocker = threading.Thread(target=lambda: RewardClient(server.url).reward(flows=inputs(0)[0], windows=inputs(0)[1]))
            queued = threading.Thread(target=lambda: RewardClient(server.url).reward(flows=inputs(1)[0], windows=inputs(1)[1]))
            # Long enough that the queue stays full while we look, however loaded the machine is.
            scorer.delay_s = 2.0
            blocker.start()
            time.sleep(0.1)
            queued.start()
            _wait_until_queue_full(server.url)
            with pytest.raises(ServiceUnavailable, match="HTTP 503: busy, retry later") as busy:
                client.reward(flows=inputs(2)[0], windows=inputs(2)[1])
            assert busy.value.status == 503
            blocker.join()
            queued.join()
    for i in range(3):
        np.testing.assert_allclose(results[i], expected(model_dir, *inputs(i)), atol=1e-5)
    # Three 0.3 s executions take ~0.9 s; a request told to come back in 2 s finishes later.
    assert max(elapsed.values()) >= 2.0, elapsed


def test_client_retries_until_a_server_that_is_still_starting_answers(model_dir):
    server = ServerThread(create_app(RewardSettings(model_dir=model_dir, log_level="warning")))
    try:
        # The port is bound but not listening yet: connections are refused, then 503 while warming up.
        timer = threading.Timer(0.5, server.start)
        timer.start()
        with RewardClient(server.url, retries=10) as client:
            result = client.reward(flows=inputs(3)[0], windows=inputs(3)[1])
        timer.join()
        np.testing.assert_allclose(result.similarity, expected(model_dir, *inputs(3)), atol=1e-5)
    finally:
        server.stop()


def test_wait_ready_names_the_unreachable_url_and_how_to_start_the_service():
    with RewardClient("http://127.0.0.1:9", retries=0) as client:
        with pytest.raises(ServiceUnavailable, match=r"reward service at http://127.0.0.1:9 is unreachable .* after 0.5 s; start it with: python -m services.reward"):
            client.wait_ready(timeout=0.5)
        with pytest.raises(ServiceUnavailable, match="unreachable after 1 tries"):
            client.reward(flows=inputs(0)[0], windows=inputs(0)[1])


def test_client_errors_carry_status_and_server_message(model_dir):
    with ServerThread(create_app(RewardSettings(model_dir=model_dir, log_level="warning"))) as server:
        with RewardClient(server.url, protocol="json") as client:
            client.wait_ready(30)
            with pytest.raises(ServiceError, match="unknown track_id 'nope'") as missing:
                client.track_embeddings("nope")
            assert missing.value.status == 404
            with pytest.raises(ValueError, match="frames must be"):
                client.reward(frames=np.zeros((1, 24, 24, 3), np.uint8), windows=inputs(0)[1])


def test_unknown_protocol_is_refused():
    with pytest.raises(ValueError, match="protocol must be one of protobuf, json"):
        RewardClient(protocol="xml")
