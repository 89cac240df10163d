"""RewardSocket against a real reward service on loopback: POST /reward over /reward/ws scores what
the encoders score, keeps its connection through refusals, reopens a dropped one, waits out a busy
service, and goes on over HTTP where a service has no such WebSocket."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from dance.data.synth_music import synth_track
from flowdance_client import RewardClient, RewardSocket, ServiceError, ServiceUnavailable, codec
from flowdance_client.proto import reward_pb2
from flowdance_client.sockets import NoSocketEndpoint
from services.common.server import ServerThread
from services.reward.app import create_app
from tests.flowdance_client.test_clients import expected, inputs, one_request_held
from tests.services.reward.support import BODY_LIMIT, metric, ready_server, settings_for, without_websockets

PATH = RewardSocket.SOCKET_PATH


@pytest.fixture(scope="module")
def server(model_dir):
    with ready_server(settings_for(model_dir)) as running:
        yield running


@pytest.fixture(scope="module")
def wav(tmp_path_factory):
    path = tmp_path_factory.mktemp("music") / "mPO2.wav"
    synth_track(path, bpm=100.0, genre="PO", seconds=3.0, seed=1)
    return path


def _socket_messages(url: str, status: int = 200) -> float:
    return metric(url, "flowdance_requests_total", endpoint=PATH, method="WS", status=str(status))


@pytest.mark.parametrize("protocol", ["protobuf", "json"])
def test_a_socket_call_scores_what_the_encoders_score(server, model_dir, protocol):
    before = _socket_messages(server.url)
    with RewardClient(server.url, protocol=protocol) as client, RewardSocket(client, transport="websocket") as socket:
        for seed in range(3):
            flows, windows = inputs(seed)
            got = socket.reward(flows=flows, windows=windows).similarity
            np.testing.assert_allclose(got, expected(model_dir, flows, windows), atol=1e-5)
        result = socket.reward(flows=flows, windows=windows, return_embeddings=True)
        assert socket.reconnects == 0
    z_f, z_m = result.z_flow, result.z_music
    np.testing.assert_allclose(result.similarity, (z_f * z_m).sum(1) / np.linalg.norm(z_f, axis=1) / np.linalg.norm(z_m, axis=1), atol=1e-5)
    assert _socket_messages(server.url) - before == 4


def test_frame_pairs_and_tracks_over_the_socket_score_as_post_reward(server, wav):
    frames = np.random.default_rng(0).integers(0, 256, (3, 2, 32, 32, 3), dtype=np.uint8)
    frames[:, 1] = np.roll(frames[:, 0], 2, axis=2)  # each pair moves 2 px
    with RewardClient(server.url) as client, RewardSocket(client) as socket:
        track = client.register_track(wav)
        music = {"track_ids": [track.track_id] * 3, "track_frames": np.array([0, 20, 40])}
        np.testing.assert_allclose(socket.reward(frames=frames, **music).similarity, client.reward(frames=frames, **music).similarity, atol=1e-6)


def test_refusals_are_raised_with_their_status_and_the_connection_goes_on(server, model_dir):
    flows, windows = inputs(4)
    with RewardClient(server.url) as client, RewardSocket(client, transport="websocket") as socket:
        with pytest.raises(ServiceError, match=r"/reward/ws: 422: .*windows") as bad:
            socket.reward(flows=flows, windows=windows[:, :5])
        assert bad.value.status == 422
        with pytest.raises(ServiceError, match="404: .*unknown track_id") as unknown:
            socket.reward(flows=flows, track_ids=["nope"], track_frames=[0])
        assert unknown.value.status == 404
        np.testing.assert_allclose(socket.reward(flows=flows, windows=windows).similarity, expected(model_dir, flows, windows), atol=1e-5)
        assert socket.reconnects == 0


def test_raw_messages_are_answered_in_their_own_form_and_errors_as_text(server, model_dir):
    flows, windows = inputs(5)
    values = {"flows": flows, "windows": windows}
    with connect(server.url.replace("http://", "ws://") + PATH, compression=None) as socket:
        for message in (b"\xff\xff not protobuf", b"x" * (BODY_LIMIT + 1)):
            socket.send(message)
            assert isinstance(answer := socket.recv(timeout=30), str)
            assert json.loads(answer)["error"]["status"] in (400, 413)
        socket.send(codec.encode(values, reward_pb2.RewardRequest, codec.JSON).decode())
        text = codec.decode(socket.recv(timeout=30).encode(), reward_pb2.RewardResponse, codec.JSON)["similarity"]
        socket.send(codec.encode(values, reward_pb2.RewardRequest, codec.PROTOBUF))
        binary = codec.decode(socket.recv(timeout=30), reward_pb2.RewardResponse, codec.PROTOBUF)["similarity"]
    np.testing.assert_allclose(text, expected(model_dir, flows, windows), atol=1e-5)
    np.testing.assert_allclose(binary, text, atol=1e-6)
    assert _socket_messages(server.url, 413) >= 1


def test_a_dropped_connection_is_opened_again_and_the_call_sent_again(server, model_dir):
    flows, windows = inputs(6)
    with RewardClient(server.url) as client, RewardSocket(client, transport="websocket") as socket:
        socket.reward(flows=flows, windows=windows)
        socket._socket.close()
        got = socket.reward(flows=flows, windows=windows).similarity
        assert socket.reconnects == 1
    np.testing.assert_allclose(got, expected(model_dir, flows, windows), atol=1e-5)


def test_a_busy_service_is_waited_out_as_its_refusal_asks(model_dir):
    with one_request_held(model_dir, retry_after_s=1) as (server, encoders):
        with RewardClient(server.url, retries=0) as impatient, RewardSocket(impatient, transport="websocket") as socket:
            with pytest.raises(ServiceUnavailable, match="503: busy, retry later") as busy:
                socket.reward(flows=inputs(2)[0], windows=inputs(2)[1])
            assert busy.value.status == 503
        results = {}

        def patient() -> None:
            with RewardClient(server.url) as client, RewardSocket(client, transport="websocket") as socket:
                results[1] = socket.reward(flows=inputs(1)[0], windows=inputs(1)[1]).similarity

        waiter = threading.Thread(target=patient)
        waiter.start()
        refused = _socket_messages(server.url, 503)
        while _socket_messages(server.url, 503) < refused + 1 and waiter.is_alive():  # its first try was refused
            waiter.join(0.02)
        encoders.hold.set()
        waiter.join(60)
    np.testing.assert_allclose(results[1], expected(model_dir, *inputs(1)), atol=1e-5)


def test_auto_goes_on_over_post_reward_where_the_service_has_no_socket(model_dir):
    flows, windows = inputs(7)

    with ServerThread(without_websockets(create_app(settings_for(model_dir)))) as running, RewardClient(running.url) as client:
        client.wait_ready(60)
        with RewardSocket(client, transport="websocket") as socket, pytest.raises(NoSocketEndpoint, match="WebSocket refused with HTTP 403"):
            socket.reward(flows=flows, windows=windows)
        with RewardSocket(client) as socket, pytest.warns(RuntimeWarning, match="over POST /reward instead"):
            got = socket.reward(flows=flows, windows=windows).similarity
        assert socket.transport == "http"
    np.testing.assert_allclose(got, expected(model_dir, flows, windows), atol=1e-5)


def test_the_socket_needs_the_api_key(model_dir):
    flows, windows = inputs(8)
    with ServerThread(create_app(settings_for(model_dir, api_key="s3cret"))) as running:
        with pytest.raises(InvalidStatus) as refused:
            connect(running.url.replace("http://", "ws://") + PATH, compression=None)
        assert refused.value.response.status_code == 401
        with RewardClient(running.url, api_key="guess") as client, RewardSocket(client) as socket:
            with pytest.raises(ServiceError, match="HTTP 401.*wrong API key") as wrong:
                socket.reward(flows=flows, windows=windows)
            assert wrong.value.status == 401 and not isinstance(wrong.value, NoSocketEndpoint)
        with RewardClient(running.url, api_key="s3cret") as client, RewardSocket(client, transport="websocket") as socket:
            client.wait_ready(60)
            np.testing.assert_allclose(socket.reward(flows=flows, windows=windows).similarity, expected(model_dir, flows, windows), atol=1e-5)
