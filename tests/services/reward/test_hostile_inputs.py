"""Requests made to crash or stall the reward service (issue 20's cases): each is answered with a
4xx naming the field, before any work, and the service keeps serving."""

from __future__ import annotations

import base64
import io
import json
import subprocess

import httpx
import imageio_ffmpeg
import numpy as np
import pytest
import soundfile as sf

from dance.data.synth_music import synth_track
from flowdance_client import RewardClient, codec
from flowdance_client.proto import common_pb2, reward_pb2
from services.reward.settings import RewardSettings
from tests.services.reward.support import ready_server

W = 121  # 2w+1 of the small config
MAX_TRACK_SECONDS = 5.0


@pytest.fixture(scope="module")
def server(model_dir):
    settings = RewardSettings(model_dir=model_dir, max_batch=16, max_track_seconds=MAX_TRACK_SECONDS, ort_intra_op_threads=1, log_level="warning")
    with ready_server(settings) as running:
        yield running


def _windows(n: int = 1) -> dict:
    return codec.tensor_to_json(np.zeros((n, W, 35), np.float32))


def _frames_body(height: int, width: int) -> dict:
    frames = codec.tensor_to_json(np.zeros((1, height, width, 3), np.uint8))
    return {"frames_a": frames, "frames_b": frames, "windows": _windows()}


def _alive(url: str) -> None:
    assert httpx.get(f"{url}/healthz", timeout=5).status_code == 200
    with RewardClient(url, retries=0) as client:
        assert client.reward(flows=np.ones((1, 2, 16, 16), np.float32), windows=np.zeros((1, W, 35), np.float32)).similarity.shape == (1,)


def _error(response: httpx.Response) -> str:
    if response.headers["content-type"] == codec.PROTOBUF:
        return common_pb2.Error.FromString(response.content).message
    return response.json()["message"]


@pytest.mark.parametrize("height,width", [(8, 40), (15, 64), (10, 300), (12, 4000)])
def test_frame_sizes_that_crash_dis_are_refused_before_they_reach_it(server, height, width):
    response = httpx.post(f"{server.url}/reward", json=_frames_body(height, width))
    assert response.status_code == 422, response.text
    assert f"frames of {height}x{width} (H x W) are not supported by DIS" in _error(response) and "px of height" in _error(response)
    _alive(server.url)


def test_sizes_next_to_the_crashing_ones_are_served(server):
    for height, width in ((16, 64), (8, 39), (48, 64)):
        response = httpx.post(f"{server.url}/reward", json=_frames_body(height, width))
        assert response.status_code == 200, (height, width, response.text)


def _flows_body(value: float, dtype: str) -> dict:
    return {"flows": codec.tensor_to_json(np.full((1, 2, 16, 16), value, dtype)), "windows": _windows()}


@pytest.mark.parametrize(
    "value,dtype,message",
    [(3e38, "float32", "flows has values up to 3e+38; at most 1e+06"), (1e300, "float64", "flows holds 512 NaN or Inf value(s) as float32"), (-1e39, "float64", "NaN or Inf")],
)
def test_values_that_overflow_float32_are_refused_in_json_and_protobuf(server, value, dtype, message):
    json_answer = httpx.post(f"{server.url}/reward", json=_flows_body(value, dtype))
    request = reward_pb2.RewardRequest()
    codec.tensor_to_proto(np.full((1, 2, 16, 16), value, dtype), request.flows)
    codec.tensor_to_proto(np.zeros((1, W, 35), np.float32), request.windows)
    proto_answer = httpx.post(f"{server.url}/reward", content=request.SerializeToString(), headers={"Content-Type": codec.PROTOBUF})
    for response in (json_answer, proto_answer):
        assert response.status_code == 422 and message in _error(response), _error(response)


@pytest.mark.parametrize(
    "body,status,message",
    [
        ('{"flows": {"dtype": "float32", "shape": [1], "data": [1e999999]}}', 422, None),
        ('{"track_ids": ["a"], "track_frames": [99999999999999999999999], "flows": {"dtype": "float32", "shape": [1, 2, 16, 16], "b64": ""}}', 422, "track_frames[0] = 99999999999999999999999 is outside the range"),
        ('{"track_ids": ["a"], "track_frames": [' + "9" * 5000 + "]}", 400, "body is not usable JSON"),
        ('{"flows": {"dtype": "int64", "shape": [1], "data": [' + str(2**70) + "]}}", 422, "flows.data must be a (nested) list of numbers"),
        ("[" * 100_000 + "]" * 100_000, 400, "nested too deeply"),
        ('{"flows": {"dtype": "float32", "shape": [1, 1], "data": ' + "[" * 900 + "1" + "]" * 900 + "}}", 422, "flows.data"),
        ('{"flows": {"dtype": "float32", "shape": [1099511627776, 1099511627776, 0], "data": []}, "windows": null}', 422, "is too large"),
        ('{"flows": {"dtype": "float32", "shape": [1, 1, 1, 1, 1, 1, 1, 1, 1], "data": [0]}}', 422, "at most 8"),
        ('{"track_ids": ["' + "a" * 10_000 + '"], "track_frames": [0], "flows": {"dtype": "float32", "shape": [1, 2, 16, 16], "b64": "' + base64.b64encode(bytes(2048)).decode() + '"}}', 422, "track_ids[0] is 10000 characters long"),
    ],
    ids=["1e999999", "int-beyond-int64", "5000-digits", "int-beyond-int64-in-tensor", "nested-100000", "nested-900", "shape-product", "too-many-dims", "long-track-id"],
)
def test_hostile_json_bodies_are_4xx(server, body, status, message):
    response = httpx.post(f"{server.url}/reward", content=body.encode(), headers={"Content-Type": codec.JSON})
    assert response.status_code == status, response.text[:300]
    if message:
        assert message in _error(response), _error(response)


def test_a_protobuf_shape_whose_product_overflows_is_422(server):
    request = reward_pb2.RewardRequest()
    request.flows.dtype = "float32"
    request.flows.shape[:] = [2**62, 2**62, 0]
    response = httpx.post(f"{server.url}/reward", content=request.SerializeToString(), headers={"Content-Type": codec.PROTOBUF})
    assert response.status_code == 422 and "flows.shape" in _error(response) and "too large" in _error(response)


@pytest.mark.parametrize(
    "filename,message",
    [("..", "has no file name"), ("a/..", "has no file name"), ("music/", "has no file name"), ("a\x00b.wav", "control characters"), ("x" * 300 + ".wav", "at most 255"), ("\ud800.wav", "lone surrogate")],
)
def test_unusable_upload_names_are_422_and_leak_no_server_path(server, wav, filename, message):
    body = json.dumps({"audio": codec.values_to_json({"audio": wav.read_bytes()}, reward_pb2.TrackUpload)["audio"], "filename": filename})
    response = httpx.post(f"{server.url}/tracks", content=body.encode(), headers={"Content-Type": codec.JSON})
    assert response.status_code == 422 and message in _error(response), response.text[:300]
    assert "/tmp" not in _error(response) and "flowdance-track-" not in _error(response)


def test_a_name_with_folders_is_reduced_to_its_base_name(server, wav):
    with RewardClient(server.url) as client:
        plain = client.register_track(wav)
    response = httpx.post(f"{server.url}/tracks", params={"filename": f"../../etc/{wav.name}"}, content=wav.read_bytes(), headers={"Content-Type": "audio/wav"})
    assert response.status_code == 200 and response.json()["track_id"] == plain.track_id and response.json()["filename"] == wav.name


def _wav_bytes(samples: np.ndarray, rate: int, fmt: str = "WAV") -> bytes:
    out = io.BytesIO()
    sf.write(out, samples, rate, format=fmt)
    return out.getvalue()


def test_audio_that_decodes_to_minutes_is_refused_from_its_header(server):
    # 600 samples at 1 Hz: a 1.2 KB file that would be 10 minutes of audio at 30720 Hz.
    tiny = _wav_bytes(np.sin(np.arange(600)).astype(np.float32) * 0.5, 1)
    response = httpx.post(f"{server.url}/tracks", params={"filename": "tiny.wav"}, content=tiny, headers={"Content-Type": "audio/wav"})
    assert response.status_code == 422 and "sample rate of 1 Hz; 4000-384000 Hz are accepted" in _error(response)
    # A quiet FLAC compresses to almost nothing: 6 s of near-silence, over the 5 s limit.
    quiet = _wav_bytes(np.zeros(8000 * 6, np.float32), 8000, "FLAC")
    response = httpx.post(f"{server.url}/tracks", params={"filename": "quiet.flac"}, content=quiet, headers={"Content-Type": "audio/flac"})
    assert response.status_code == 422 and "is 6 s long; this service takes tracks of at most 5 s" in _error(response)


def test_a_track_at_the_limit_is_accepted(server, tmp_path):
    song = tmp_path / "mHO1.wav"
    synth_track(song, 115.0, "HO", MAX_TRACK_SECONDS - 0.5, seed=3)
    with RewardClient(server.url) as client:
        assert client.register_track(song).frames == int((MAX_TRACK_SECONDS - 0.5) * 30720) // 512 + 1


def _m4a(tmp_path, seconds: float) -> bytes:
    """AAC in MP4, which libsndfile cannot read: written by ffmpeg from a synthetic song."""
    synth_track(tmp_path / "song.wav", 120.0, "PO", seconds, seed=1)
    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-y", "-i", str(tmp_path / "song.wav"), "-c:a", "aac",
                    str(tmp_path / "song.m4a")], check=True)
    return (tmp_path / "song.m4a").read_bytes()


def test_an_m4a_upload_is_decoded_by_ffmpeg_within_the_length_limit(server, tmp_path):
    response = httpx.post(f"{server.url}/tracks", params={"filename": "song.m4a"}, content=_m4a(tmp_path, 3.0),
                          headers={"Content-Type": "audio/mp4"}, timeout=120)
    assert response.status_code in (200, 201), response.text
    # 3 s of audio at 60 FPS; AAC's priming and padding may add a frame or two.
    assert abs(response.json()["frames"] - (3 * 30720) // 512) <= 4
    response = httpx.post(f"{server.url}/tracks", params={"filename": "long.m4a"}, content=_m4a(tmp_path, 7.0),
                          headers={"Content-Type": "audio/mp4"}, timeout=120)
    assert response.status_code == 422 and "at most 5 s" in _error(response)


def test_nothing_above_was_answered_500_and_the_connection_stays_open(server):
    text = httpx.get(f"{server.url}/metrics").text
    assert 'status="500"' not in text
    with httpx.Client(base_url=server.url) as http:
        for _ in range(3):
            assert http.post("/reward", content=b"[" * 100_000, headers={"Content-Type": codec.JSON}).status_code == 400
        assert http.get("/healthz").status_code == 200
    _alive(server.url)
