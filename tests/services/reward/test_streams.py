"""Frame streams over real HTTP and a real WebSocket: POST /streams and /streams/ws score (stream's
last frame, new frame) exactly as POST /reward scores the pair, recover from a lost stream or
connection, answer bad messages without closing, and stay bounded."""

from __future__ import annotations

import json
import re
import socket
import threading

import httpx
import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from flowdance_client import FrameStreams, RewardClient, ServiceError, ServiceUnavailable, codec
from flowdance_client.proto import common_pb2, reward_pb2
from flowdance_client.sockets import NoSocketEndpoint
from flowdance_client.streams import SOCKET_PATH
from services.common.server import ServerThread
from services.reward.app import create_app
from services.reward.streams import StreamStore, UnknownStreams
from tests.services.reward.support import BODY_LIMIT, metric, ready_server, settings_for, without_websockets

SIZE = 32


def _frames(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8)


def _moving(steps: int, n: int) -> list[np.ndarray]:
    """A textured square per env sliding right 2 px a step: frames with real motion between them."""
    base = _frames(n, 0)
    return [np.roll(base, 2 * t, axis=2) for t in range(steps)]


@pytest.fixture(scope="module")
def server(model_dir):
    with ready_server(settings_for(model_dir, stream_slots=3, stream_ttl_s=600.0)) as running:
        yield running


@pytest.fixture(scope="module")
def track(server, wav):
    with RewardClient(server.url) as client:
        return client.register_track(wav)


def _music(track, n: int, t: int) -> dict:
    return {"track_ids": [track.track_id] * n, "track_frames": np.arange(n) + 10 * t}


def _socket_url(server) -> str:
    return server.url.replace("http://", "ws://") + SOCKET_PATH


def _socket_messages(url: str, status: int = 200) -> float:
    return metric(url, "flowdance_requests_total", endpoint=SOCKET_PATH, method="WS", status=str(status))


@pytest.mark.parametrize("transport", ["websocket", "http"])
def test_a_stream_step_scores_what_the_frame_pair_scores(server, track, transport):
    frames = _moving(4, 2)
    before = _socket_messages(server.url)
    with RewardClient(server.url) as client, FrameStreams(client, 2, transport=transport) as streams:
        streams.start(range(2), frames[0])
        for t in range(1, 4):
            got = streams.reward(frames[t], **_music(track, 2, t)).similarity
            # The same pair through POST /reward, the route that gets both frames.
            expected = client.reward(frames=np.stack([frames[t - 1], frames[t]], 1), **_music(track, 2, t)).similarity
            np.testing.assert_allclose(got, expected, atol=1e-6)
        assert streams.resent_steps == 0
    assert _socket_messages(server.url) - before == (3 if transport == "websocket" else 0)


def test_an_unknown_stream_is_a_409_that_changes_nothing_and_the_previous_frame_fixes_it(server, track):
    frames = _moving(2, 1)
    with RewardClient(server.url) as client:
        with pytest.raises(ServiceError, match="unknown stream.*never-seen") as refused:
            client.stream_step(["never-seen"], frames[1], **_music(track, 1, 0))
        assert refused.value.status == 409
        given = client.stream_step(["never-seen"], frames[1], previous=frames[0], previous_rows=[0], **_music(track, 1, 0)).similarity
        expected = client.reward(frames=np.stack([frames[0], frames[1]], 1), **_music(track, 1, 0)).similarity
        np.testing.assert_allclose(given, expected, atol=1e-6)
        # Now the service holds frames[1] as the stream's last frame: a still frame scores like a still pair.
        still = client.stream_step(["never-seen"], frames[1], **_music(track, 1, 1)).similarity
        np.testing.assert_allclose(still, client.reward(frames=np.stack([frames[1], frames[1]], 1), **_music(track, 1, 1)).similarity, atol=1e-6)


def test_a_frame_of_another_size_is_a_409_that_says_so(server, track):
    small, large = _frames(1, 3), np.random.default_rng(4).integers(0, 256, (1, 48, 40, 3), dtype=np.uint8)
    with RewardClient(server.url) as client:
        client.stream_step(["resized"], small, previous=small, previous_rows=[0], **_music(track, 1, 0))
        with pytest.raises(ServiceError, match=r"unknown stream.*resized.*the last frame of resized is 32x32, the new one 40x48") as refused:
            client.stream_step(["resized"], large, **_music(track, 1, 0))
        assert refused.value.status == 409
        # Refused, nothing changed: the stream still holds its 32 px frame.
        still = client.stream_step(["resized"], small, **_music(track, 1, 1)).similarity
        np.testing.assert_allclose(still, client.reward(frames=np.stack([small, small], 1), **_music(track, 1, 1)).similarity, atol=1e-6)


def test_streams_survive_a_restarted_service(model_dir, wav):
    frames = _moving(3, 2)
    settings = settings_for(model_dir)
    with ServerThread(create_app(settings)) as first:
        client = RewardClient(first.url)
        client.wait_ready(60)
        track = client.register_track(wav)
        streams = FrameStreams(client, 2)
        streams.start(range(2), frames[0])
        streams.reward(frames[1], **_music(track, 2, 1))
        port = first.port
        client.close()
    # The same port, a new process state: no streams, no tracks.
    with ServerThread(create_app(settings), port=port) as second:
        with RewardClient(second.url) as client:
            client.wait_ready(60)
            client.register_track(wav)
            streams.client = client
            got = streams.reward(frames[2], **_music(track, 2, 2)).similarity
            expected = client.reward(frames=np.stack([frames[1], frames[2]], 1), **_music(track, 2, 2)).similarity
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert streams.resent_steps == 1


def test_the_fourth_stream_evicts_the_least_recently_used_of_three(server, track):
    frames = _frames(1, 1)
    with RewardClient(server.url) as client:
        for sid in ("e-a", "e-b", "e-c", "e-d"):
            client.stream_step([sid], frames, previous=frames, previous_rows=[0], **_music(track, 1, 0))
        client.stream_step(["e-d"], frames, **_music(track, 1, 0))  # still held
        with pytest.raises(ServiceError, match="unknown stream.*e-a"):
            client.stream_step(["e-a"], frames, **_music(track, 1, 0))
        text = httpx.get(f"{server.url}/metrics").text
        assert re.search(r'^flowdance_cache_entries\{cache="streams"\} 3\.0$', text, re.M)
        assert re.search(rf'^flowdance_cache_bytes\{{cache="streams"\}} {3 * SIZE * SIZE * 3}\.0$', text, re.M)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda v: v.update(stream_ids=["x", "x"]), "appears more than once"),
        (lambda v: v.update(stream_ids=["x"]), "stream_ids has 1 ids but frames has 2"),
        (lambda v: v.update(stream_ids=["x" * 65, "y"]), "stream ids need 1 to 64"),
        (lambda v: v.update(previous_rows=np.array([0, 0])), "distinct rows"),
        (lambda v: v.update(previous_rows=np.array([0, 5])), r"distinct rows in \[0, 2\)"),
        (lambda v: v.update(previous=np.zeros((2, SIZE, SIZE, 3), np.float32)), "previous must be uint8"),
        (lambda v: v.update(frames=np.zeros((2, SIZE, SIZE), np.uint8)), "frames must be uint8 RGB"),
        (lambda v: v.pop("previous"), "no previous frames were given"),
    ],
)
def test_malformed_stream_steps_are_422_naming_the_field(server, track, change, message):
    values = {"stream_ids": ["x", "y"], "frames": _frames(2, 3), "previous": _frames(2, 4), "previous_rows": np.array([0, 1]), **_music(track, 2, 0)}
    change(values)
    body = codec.encode(values, reward_pb2.StreamRequest, codec.PROTOBUF)
    response = httpx.post(f"{server.url}/streams", content=body, headers={"Content-Type": codec.PROTOBUF})
    assert response.status_code == 422
    assert re.search(message, codec.decode(response.content, common_pb2.Error, codec.PROTOBUF)["message"])


def test_a_stream_step_sends_half_the_bytes_of_frame_pairs(track):
    frames = _frames(8, 5)
    music = _music(track, 8, 0)
    step = codec.encode({"stream_ids": [f"s-{i}" for i in range(8)], "frames": frames, **music}, reward_pb2.StreamRequest, codec.PROTOBUF)
    pairs = codec.encode({"frames_a": frames, "frames_b": frames, **music}, reward_pb2.RewardRequest, codec.PROTOBUF)
    assert len(step) < 0.55 * len(pairs)


def test_the_store_expires_streams_unused_for_the_ttl(monkeypatch):
    now = [0.0]
    monkeypatch.setattr("services.reward.streams.time.monotonic", lambda: now[0])
    store = StreamStore(capacity=10, max_bytes=10**6, ttl_s=5.0)
    frame = np.zeros((1, 4, 4, 3), np.uint8)
    store.advance(["old"], frame)
    now[0] = 3.0
    store.advance(["new"], frame + 1)
    now[0] = 6.0  # "old" unused for 6 s > 5, "new" for 3 s
    with pytest.raises(UnknownStreams) as missing:
        store.previous(["old", "new"], frame, {})
    assert missing.value.stream_ids == ["old"]
    assert len(store) == 1 and store.nbytes == 48
    np.testing.assert_array_equal(store.previous(["new"], frame, {}), frame + 1)


def test_the_store_drops_the_least_recently_used_beyond_its_bytes():
    store = StreamStore(capacity=10, max_bytes=100, ttl_s=60.0)
    frames = np.zeros((3, 4, 4, 3), np.uint8)  # 48 bytes each: two fit in 100
    store.advance(["a", "b"], frames[:2])
    store.advance(["a"], frames[:1])  # a used last, so b goes first
    store.advance(["c"], frames[:1])
    assert store.nbytes == 96 and len(store) == 2
    with pytest.raises(UnknownStreams, match="b"):
        store.previous(["b"], frames[:1], {})


def _step_message(values: dict) -> bytes:
    return codec.encode(values, reward_pb2.StreamRequest, codec.PROTOBUF)


def test_socket_errors_are_answered_with_their_status_and_the_connection_stays_open(server, track):
    frames = _moving(2, 1)
    music = _music(track, 1, 0)
    with connect(_socket_url(server), compression=None) as socket:
        answers = []
        for message in [
            b"\xff\xff not protobuf",                                                           # 400
            _step_message({"stream_ids": ["w", "w"], "frames": _frames(2, 3), **_music(track, 2, 0)}),  # 422
            _step_message({"stream_ids": ["w-unknown"], "frames": frames[1], **music}),        # 409
            b"x" * (BODY_LIMIT + 1),                                                            # 413
        ]:
            socket.send(message)
            answers.append(json.loads(socket.recv(timeout=30))["error"])
        assert [a["status"] for a in answers] == [400, 422, 409, 413]
        assert "appears more than once" in answers[1]["message"] and "w-unknown" in answers[2]["message"]
        # The same connection still scores, in protobuf (binary) and in JSON (text).
        socket.send(_step_message({"stream_ids": ["w-known"], "frames": frames[1], "previous": frames[0], "previous_rows": np.array([0]), **music}))
        binary = codec.decode(socket.recv(timeout=30), reward_pb2.RewardResponse, codec.PROTOBUF)["similarity"]
        socket.send(codec.encode({"stream_ids": ["w-known"], "frames": frames[1], **music}, reward_pb2.StreamRequest, codec.JSON).decode())
        text = codec.decode(socket.recv(timeout=30).encode(), reward_pb2.RewardResponse, codec.JSON)["similarity"]
    with RewardClient(server.url) as client:
        np.testing.assert_allclose(binary, client.reward(frames=np.stack([frames[0], frames[1]], 1), **music).similarity, atol=1e-6)
        # Its second step: the stream's last frame was frames[1], so a still pair.
        np.testing.assert_allclose(text, client.reward(frames=np.stack([frames[1], frames[1]], 1), **music).similarity, atol=1e-6)
    assert _socket_messages(server.url, 409) >= 1 and _socket_messages(server.url, 413) >= 1


def test_a_step_retried_on_a_new_connection_sends_every_previous_frame(server, track):
    """A connection lost after the service took a step (and kept its frame) but before its answer
    arrived: the retry on a new connection must not score (new frame, new frame)."""
    frames = _moving(3, 2)
    with RewardClient(server.url) as client, FrameStreams(client, 2, transport="websocket") as streams:
        streams.start(range(2), frames[0])
        streams.reward(frames[1], **_music(track, 2, 1))
        # The service takes step 2 (as if the answer were then lost) ...
        client.stream_step(streams.ids, frames[2], **_music(track, 2, 2))
        streams.socket._socket.close()  # ... and the connection drops.
        got = streams.reward(frames[2], **_music(track, 2, 2)).similarity
        expected = client.reward(frames=np.stack([frames[1], frames[2]], 1), **_music(track, 2, 2)).similarity
        assert streams.socket.reconnects == 1 and streams.resent_steps == 0
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_the_socket_needs_the_api_key(model_dir, wav):
    frames = _moving(2, 1)
    with ServerThread(create_app(settings_for(model_dir, api_key="s3cret"))) as running:
        with pytest.raises(InvalidStatus) as refused:
            connect(_socket_url(running), compression=None)
        assert refused.value.response.status_code == 401
        with RewardClient(running.url, api_key="guess") as client:
            with pytest.raises(ServiceError, match="HTTP 401.*wrong API key") as wrong:
                FrameStreams(client, 1, transport="auto").socket.step(["k"], frames[1], previous=frames[0], previous_rows=[0], windows=np.zeros((1, 1, 35), np.float32))
            assert wrong.value.status == 401 and not isinstance(wrong.value, NoSocketEndpoint)
        with RewardClient(running.url, api_key="s3cret") as client:
            client.wait_ready(60)
            track = client.register_track(wav)
            with FrameStreams(client, 1, transport="websocket") as streams:
                streams.start([0], frames[0])
                got = streams.reward(frames[1], **_music(track, 1, 0)).similarity
            np.testing.assert_allclose(got, client.reward(frames=np.stack([frames[0], frames[1]], 1), **_music(track, 1, 0)).similarity, atol=1e-6)


def test_auto_falls_back_to_post_streams_where_the_service_has_no_socket(model_dir, wav):
    frames = _moving(2, 1)
    with ServerThread(without_websockets(create_app(settings_for(model_dir)))) as running, RewardClient(running.url) as client:
        client.wait_ready(60)
        track = client.register_track(wav)
        with FrameStreams(client, 1, transport="websocket") as streams, pytest.raises(NoSocketEndpoint, match="WebSocket refused with HTTP 403"):
            streams.start([0], frames[0])
            streams.reward(frames[1], **_music(track, 1, 0))
        with FrameStreams(client, 1) as streams, pytest.warns(RuntimeWarning, match="over POST /streams instead"):
            streams.start([0], frames[0])
            got = streams.reward(frames[1], **_music(track, 1, 0)).similarity
        assert streams.socket is None
        np.testing.assert_allclose(got, client.reward(frames=np.stack([frames[0], frames[1]], 1), **_music(track, 1, 0)).similarity, atol=1e-6)


def _read_message(conn: socket.socket, pending: bytes) -> tuple[bytes, bytes]:
    """One HTTP/1.1 message (head and Content-Length body) off ``conn``, and what followed it."""
    while b"\r\n\r\n" not in pending:
        chunk = conn.recv(65536)
        if not chunk:
            raise ConnectionError("closed")
        pending += chunk
    head, rest = pending.split(b"\r\n\r\n", 1)
    length = next((int(line.split(b":", 1)[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:")), 0)
    while len(rest) < length:
        chunk = conn.recv(65536)
        if not chunk:
            raise ConnectionError("closed")
        rest += chunk
    return head + b"\r\n\r\n" + rest[:length], rest[length:]


class AnswerLostOnce:
    """A TCP proxy on loopback in front of ``upstream``: it passes requests and answers on, except
    that it drops the connection instead of passing on the answer to the ``nth`` POST /streams,
    which the service has already taken: what a network failure at the wrong moment does."""

    def __init__(self, upstream_port: int, nth: int) -> None:
        self.upstream_port = upstream_port
        self.nth = nth
        self.steps = 0
        self.dropped = 0
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self._listener.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        with conn, socket.create_connection(("127.0.0.1", self.upstream_port)) as upstream:
            pending, upstream_pending = b"", b""
            try:
                while True:
                    request, pending = _read_message(conn, pending)
                    upstream.sendall(request)
                    answer, upstream_pending = _read_message(upstream, upstream_pending)
                    if request.startswith(b"POST /streams "):
                        self.steps += 1
                        if self.steps == self.nth:
                            self.dropped += 1
                            return
                    conn.sendall(answer)
            except (ConnectionError, OSError):
                return

    def close(self) -> None:
        self._listener.close()


def test_a_post_streams_step_retried_after_a_lost_answer_sends_every_previous_frame(server, track):
    frames = _moving(3, 2)
    # The second step's answer: the first sends every previous frame anyway (the streams are new).
    proxy = AnswerLostOnce(server.port, nth=2)
    try:
        with RewardClient(proxy.url) as client, FrameStreams(client, 2, transport="http") as streams:
            streams.start(range(2), frames[0])
            streams.reward(frames[1], **_music(track, 2, 1))
            got = streams.reward(frames[2], **_music(track, 2, 2)).similarity  # answered on the retry
    finally:
        proxy.close()
    assert proxy.dropped == 1
    with RewardClient(server.url) as client:
        expected = client.reward(frames=np.stack([frames[1], frames[2]], 1), **_music(track, 2, 2)).similarity
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_a_step_over_the_servers_message_bound_is_a_413_not_a_retried_connection(model_dir):
    big = np.zeros((1, 600, 600, 3), np.uint8)  # 1.08 MB, over the 1 MiB bound below
    with ServerThread(create_app(settings_for(model_dir)), ws_max_size=BODY_LIMIT) as running, RewardClient(running.url) as client:
        client.wait_ready(60)
        with FrameStreams(client, 1, transport="websocket") as streams, pytest.raises(ServiceError, match="over the service's limit") as refused:
            streams.start([0], big)
            streams.reward(big, windows=np.zeros((1, 121, 35), np.float32))
    assert refused.value.status == 413 and not isinstance(refused.value, ServiceUnavailable)


def test_a_client_that_leaves_before_its_answer_leaves_no_error_and_the_service_serving(server, track, caplog):
    frames = _moving(2, 8)
    step = _step_message({"stream_ids": [f"gone-{i}" for i in range(8)], "frames": frames[1], "previous": frames[0], "previous_rows": np.arange(8), **_music(track, 8, 0)})
    with caplog.at_level("ERROR"):
        for _ in range(3):
            socket = connect(_socket_url(server), compression=None)
            socket.send(step)
            socket.close()  # before the answer
        with RewardClient(server.url) as client, FrameStreams(client, 8, transport="websocket") as streams:
            streams.start(range(8), frames[0])
            got = streams.reward(frames[1], **_music(track, 8, 0)).similarity
            np.testing.assert_allclose(got, client.reward(frames=np.stack([frames[0], frames[1]], 1), **_music(track, 8, 0)).similarity, atol=1e-6)
    assert [r.getMessage() for r in caplog.records if r.levelname == "ERROR"] == []
