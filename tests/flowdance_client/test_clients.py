"""RewardClient against a real reward service on loopback: retries, readiness, errors."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from dance.data.synth_music import synth_track
from dance.reward import export
from dance.reward.preprocess import prepare_flow
from dance.reward.runtime import OnnxEncoders
from flowdance_client import RewardClient, ServiceError, ServiceUnavailable
from flowdance_client.clients import RETRY_DEADLINE_S
from services.common.server import ServerThread
from services.reward.app import create_app
from services.reward.settings import RewardSettings
from tests.services.reward.support import metric

REPO = Path(__file__).resolve().parents[3]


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


class HeldEncoders(OnnxEncoders):
    """The real encoders whose flow executions wait while ``hold`` is clear."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.hold = threading.Event()
        self.hold.set()

    def encode_flow(self, flow):
        self.hold.wait(30)
        return super().encode_flow(flow)


def inputs(seed: int):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((1, 2, 24, 24)) * 2).astype(np.float32), rng.standard_normal((1, 121, 35)).astype(np.float32)


def _wait_until_admitted(url: str, rows: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if re.search(rf'^flowdance_admitted_items\{{model="reward"\}} {rows}\.0$', httpx.get(f"{url}/metrics").text, flags=re.M):
            return
        time.sleep(0.02)
    raise AssertionError(f"{rows} rows were never admitted")


@contextmanager
def one_request_held(model_dir, retry_after_s: float) -> Iterator[tuple[ServerThread, HeldEncoders]]:
    """A reward service with room for one request (every other one is refused 503 with
    ``Retry-After: retry_after_s``), that one request admitted and held in its flow encoder until
    the caller sets ``encoders.hold``; yields (server, encoders)."""
    encoders = HeldEncoders(model_dir, intra_op_threads=1)
    settings = RewardSettings(model_dir=model_dir, max_batch=1, queue_size=1, max_wait_ms=0.0, retry_after_s=retry_after_s, log_level="warning")
    with ServerThread(create_app(settings, encoders)) as server:
        with RewardClient(server.url) as client:
            client.wait_ready(30)
        encoders.hold.clear()
        blocker = threading.Thread(target=lambda: RewardClient(server.url).reward(flows=inputs(0)[0], windows=inputs(0)[1]))
        blocker.start()
        _wait_until_admitted(server.url, 1)
        try:
            yield server, encoders
        finally:
            encoders.hold.set()
            blocker.join(60)


def test_client_retries_503_honouring_retry_after_until_its_deadline(model_dir):
    with one_request_held(model_dir, retry_after_s=2) as (server, encoders):
        with RewardClient(server.url, retries=0) as impatient:
            with pytest.raises(ServiceUnavailable, match="HTTP 503: busy, retry later") as busy:
                impatient.reward(flows=inputs(2)[0], windows=inputs(2)[1])
            assert busy.value.status == 503
        with RewardClient(server.url, retry_deadline_s=1.0) as short:
            started = time.monotonic()
            with pytest.raises(ServiceUnavailable, match=r"HTTP 503: busy.* after 2 tries"):
                short.reward(flows=inputs(2)[0], windows=inputs(2)[1])
            # Told to come back in 2 s, it came back once at its 1 s deadline and gave up.
            assert 1.0 <= time.monotonic() - started < 1.8
        results, elapsed = {}, {}

        def patient() -> None:
            with RewardClient(server.url) as client:
                started = time.monotonic()
                results[1] = client.reward(flows=inputs(1)[0], windows=inputs(1)[1]).similarity
                elapsed[1] = time.monotonic() - started

        def refusals() -> float:
            return metric(server.url, "flowdance_queue_rejections_total", model="reward")

        refused = refusals()
        waiter = threading.Thread(target=patient)
        waiter.start()
        deadline = time.monotonic() + 30
        while refusals() == refused and time.monotonic() < deadline:  # its first try was refused (not a fixed sleep: slow machines)
            time.sleep(0.02)
        encoders.hold.set()
        waiter.join()
    np.testing.assert_allclose(results[1], expected(model_dir, *inputs(1)), atol=1e-5)
    # Its first try was refused with Retry-After: 2, so it succeeded no sooner than 2 s later.
    assert elapsed[1] >= 2.0, elapsed


def test_the_pause_a_refusal_asks_for_prefers_retry_after_ms_and_is_bounded():
    from flowdance_client.clients import BACKOFF_MAX_S, retry_after_seconds

    assert retry_after_seconds(httpx.Headers({"Retry-After": "2"})) == 2.0
    assert retry_after_seconds(httpx.Headers({"Retry-After": "1", "Retry-After-Ms": "150"})) == 0.15
    # A malformed finer hint falls back to the seconds; neither readable: None (the client's backoff).
    assert retry_after_seconds(httpx.Headers({"Retry-After": "1", "Retry-After-Ms": "soon"})) == 1.0
    assert retry_after_seconds(httpx.Headers({"Retry-After": "Wed, 21 Oct 2026 07:28:00 GMT"})) is None
    assert retry_after_seconds(httpx.Headers({"Retry-After-Ms": "nan"})) is None
    assert retry_after_seconds(httpx.Headers({})) is None
    assert retry_after_seconds(httpx.Headers({"Retry-After": "-3"})) == 0.0
    assert retry_after_seconds(httpx.Headers({"Retry-After": "3600"})) == BACKOFF_MAX_S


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
        with pytest.raises(ServiceUnavailable, match=r"unreachable \(ConnectError.* after 1 tries"):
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


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _reward_process(model_dir: Path, port: int, log: Path, **settings: str) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", FLOWDANCE_CACHE_DIR=str(log.parent), FLOWDANCE_MODEL_DIR=str(model_dir), FLOWDANCE_ORT_INTRA_OP_THREADS="1")
    env.update({f"FLOWDANCE_{k.upper()}": v for k, v in settings.items()})
    return subprocess.Popen([sys.executable, "-m", "services.reward", "--port", str(port)], cwd=REPO, env=env, stdout=log.open("ab"), stderr=subprocess.STDOUT)


def _kill(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)


def _registrations(url: str) -> float:
    match = re.search(r'^flowdance_requests_total\{endpoint="/tracks",method="POST",status="200"\} ([0-9.]+)$', httpx.get(f"{url}/metrics").text, re.M)
    return float(match.group(1)) if match else 0.0


@pytest.mark.parametrize("track_store", [False, True], ids=["re-registered", "from-the-track-store"])
def test_a_client_rides_out_a_kill_9_and_restart_of_the_reward_service(model_dir, tmp_path, track_store):
    """The client waits through the restart (connection refused, then 503 while warming up) and
    gets its track back: from the restarted service's track store, or by uploading it again."""
    song = tmp_path / "mBR0.wav"
    synth_track(song, 80.0, "BR", 3.0, seed=1)
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    settings = {"track_store": str(tmp_path / "store")} if track_store else {}
    process = _reward_process(model_dir, port, tmp_path / "reward.log", **settings)
    try:
        with RewardClient(url) as client:
            client.wait_ready(120)
            track = client.register_track(song)
            frames = np.array([0, 60, 120])
            flows = (np.random.default_rng(4).standard_normal((3, 2, 24, 24)) * 2).astype(np.float32)
            before = client.reward(flows=flows, track_ids=[track.track_id] * 3, track_frames=frames).similarity
            _kill(process)
            process = _reward_process(model_dir, port, tmp_path / "reward.log", **settings)
            started = time.monotonic()
            after = client.reward(flows=flows, track_ids=[track.track_id] * 3, track_frames=frames).similarity
            assert time.monotonic() - started < RETRY_DEADLINE_S
            embeddings = client.track_embeddings(track.track_id)
        assert embeddings.shape == (track.frames, 512)
        np.testing.assert_array_equal(after, before)
        assert _registrations(url) == (0 if track_store else 1)
    finally:
        _kill(process)


def test_a_proxys_500_is_retried_but_the_services_own_500_is_not():
    """Ray Serve's proxy answers 500 in plain text when the replica serving a request dies: another
    try reaches a live replica. A 500 the service wrote (flowdance.Error) would only fail again."""
    answers = {"proxy": [httpx.Response(500, text="Internal Server Error"), httpx.Response(200, json={"track_id": "t1", "frames": 3})],
               "service": [httpx.Response(500, json={"status": 500, "message": "internal error"}), httpx.Response(200, json={"track_id": "t1"})]}
    tried = []

    def answer(request: httpx.Request) -> httpx.Response:
        tried.append(request.url.path)
        return answers[request.url.path.split("/")[1]].pop(0)

    with RewardClient("http://test", protocol="json") as client:
        client._http = httpx.Client(base_url="http://test", transport=httpx.MockTransport(answer))
        assert client._call("GET", "/proxy/tracks/t1").status_code == 200
        with pytest.raises(ServiceError, match="HTTP 500: internal error") as failed:
            client._call("GET", "/service/tracks/t1")
    assert failed.value.status == 500 and not isinstance(failed.value, ServiceUnavailable)
    assert tried == ["/proxy/tracks/t1", "/proxy/tracks/t1", "/service/tracks/t1"]


def test_a_refusals_ticket_is_sent_back_after_exactly_the_wait_it_asked_for(monkeypatch):
    """The service side is tested on a real server (tests/services/reward/test_reward_api.py); here
    the transport is scripted so that the client's headers and pauses can be read exactly."""
    import flowdance_client.clients as clients_module

    busy = {"Retry-After": "1", "Retry-After-Ms": "40"}
    answers = [httpx.Response(503, headers={**busy, "Retry-Ticket": "7"}, json={"message": "busy"}),
               httpx.Response(503, headers={**busy, "Retry-Ticket": "7"}, json={"message": "busy"}),
               httpx.Response(200, json={"track_id": "t1"}),
               httpx.Response(503, headers=busy, json={"message": "busy"}),
               httpx.Response(200, json={"track_id": "t1"})]
    tickets, pauses = [], []

    def answer(request: httpx.Request) -> httpx.Response:
        tickets.append(request.headers.get("retry-ticket"))
        return answers.pop(0)

    monkeypatch.setattr(clients_module.time, "sleep", pauses.append)
    with RewardClient("http://test", protocol="json") as client:
        client._http = httpx.Client(base_url="http://test", transport=httpx.MockTransport(answer))
        assert client._call("POST", "/reward", content=b"{}", content_type="application/json").status_code == 200
        assert client._call("POST", "/reward", content=b"{}", content_type="application/json").status_code == 200
    # Every first try asks; the ticket goes back with each retry of that call, and the next call asks anew.
    assert tickets == ["ask", "7", "7", "ask", "ask"]
    # With a ticket the wait is what was asked (its room is held then); without, up to 50 % more.
    assert pauses[:2] == [0.04, 0.04] and 0.04 <= pauses[2] <= 0.06
