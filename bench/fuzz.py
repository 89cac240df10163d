"""Fuzzing both services from their OpenAPI documents: no answer >= 500, no crash, every answer
documented.

    python -m bench.fuzz --examples 5000 --out bench/results/fuzz.md
    python -m bench.fuzz --quick

Requests are drawn by hypothesis (deterministic: ``derandomize``, no example database) from each
operation of ``/openapi.json``: JSON bodies built from the operation's schema, then mutated
(fields dropped, values replaced by values of other types, extreme numbers, odd shapes and
dtypes, nesting), protobuf bodies of valid messages with mutated tensors or random bytes, raw
audio bodies (truncated and corrupted wav, odd sample rates), odd query strings and path
parameters. Each answer is checked: status < 500, status documented for the operation, a body in
a documented media type. The service runs as its own process, so a crash shows as a dead process
(counted) rather than killing the fuzzer. Then the hand-made cases of issue 20 (`HOSTILE`).
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import struct
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.common import BenchError, ServiceProcess, bench_main, ensure_model, machine_info, markdown_table, report_header, write_report
from flowdance_client import codec
from flowdance_client.proto import common_pb2, flow_pb2, reward_pb2

PROG = "python -m bench.fuzz"
REQUEST_TIMEOUT_S = 30.0
MESSAGES = {"RewardRequest": reward_pb2.RewardRequest, "StreamRequest": reward_pb2.StreamRequest, "TrackUpload": reward_pb2.TrackUpload, "FlowRequest": flow_pb2.FlowRequest}
DTYPES = list(codec.WIRE_DTYPES)
EXTREMES = [0, -0.0, 1, -1, 255, 256, -(2**63), 2**63 - 1, 2**63, 2**64, 10**30, 3e38, -3.4e38, 1e300, 1e-320, float("inf"), float("nan")]


@dataclass(frozen=True)
class Request:
    method: str
    path: str
    content: bytes | None = None
    content_type: str | None = None
    params: dict[str, str] = field(default_factory=dict)
    kind: str = ""

    def describe(self) -> str:
        return f"{self.method} {self.path} [{self.kind}] {self.content_type or ''} {len(self.content or b'')} B {self.params or ''}"


# --- strategies -----------------------------------------------------------------------------

numbers = st.one_of(st.integers(-300, 300), st.sampled_from(EXTREMES), st.floats(allow_nan=True, allow_infinity=True))
small_shapes = st.lists(st.integers(0, 70), min_size=0, max_size=6)
odd_shapes = st.one_of(small_shapes, st.lists(st.sampled_from([0, 1, 2, 2**31, 2**40, 2**62, -1]), max_size=5), st.just("3"), st.just([1.5]), st.just([True]))
json_leaf = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=20))
json_any = st.recursive(json_leaf, lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)), max_leaves=12)


@st.composite
def good_tensor(draw, shapes: list[tuple[int, ...]]) -> np.ndarray:
    """Arrays of shapes a service expects (frames, flows, windows), with a dtype drawn at random."""
    shape = draw(st.sampled_from(shapes))
    dtype = draw(st.sampled_from(["uint8", "float32", "float64", "float16", "int64"]))
    fill = draw(st.sampled_from(["zeros", "random", "extreme"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    if fill == "zeros":
        array = np.zeros(shape)
    elif fill == "random":
        array = rng.integers(0, 256, shape)
    else:
        array = np.full(shape, draw(st.sampled_from([3e38, -3e38, 1e6, 1e7, 65504.0, 1e300])))
    with np.errstate(over="ignore", invalid="ignore"):
        return array.astype(dtype)


SHAPES = {
    "frames_a": [(1, 16, 16, 3), (2, 32, 32, 3), (1, 8, 64, 3), (1, 12, 12, 3), (1, 10, 300, 3), (1, 64, 8, 3), (1, 7, 7, 3), (2, 24, 40, 3)],
    "flows": [(1, 2, 16, 16), (2, 2, 8, 8), (1, 2, 1, 1), (1, 3, 16, 16), (1, 2, 64, 64)],
    "windows": [(1, 121, 35), (2, 121, 35), (1, 7, 35), (1, 121, 34)],
    "embeddings": [(1, 512)],
}
SHAPES["frames_b"] = SHAPES["frames"] = SHAPES["previous"] = SHAPES["frames_a"]


@st.composite
def json_tensor(draw, name: str) -> Any:
    """A JSON Tensor: well formed (data or b64), or broken in one way."""
    form = draw(st.sampled_from(["data", "nested", "b64", "broken", "garbage"]))
    if form == "garbage":
        return draw(json_any)
    array = draw(good_tensor(SHAPES.get(name, SHAPES["flows"])))
    if form == "data":
        obj = {"dtype": array.dtype.name, "shape": list(array.shape), "data": array.ravel().tolist()}
    elif form == "nested":
        obj = {"dtype": array.dtype.name, "shape": list(array.shape), "data": array.tolist()}
    elif form == "b64":
        obj = {"dtype": array.dtype.name, "shape": list(array.shape), "b64": base64.b64encode(array.astype(array.dtype.newbyteorder("<")).tobytes()).decode()}
    else:
        obj = {"dtype": array.dtype.name, "shape": list(array.shape), "data": array.ravel().tolist()[:50]}
        key = draw(st.sampled_from(["dtype", "shape", "data", "extra", "both"]))
        if key == "dtype":
            obj["dtype"] = draw(st.one_of(st.text(max_size=8), st.sampled_from(["bool", "int32", "float128", "<f4"]), json_leaf))
        elif key == "shape":
            obj["shape"] = draw(odd_shapes)
        elif key == "data":
            obj["data"] = draw(st.one_of(st.lists(numbers, max_size=30), json_any))
        elif key == "extra":
            obj["b64"] = draw(st.text(max_size=30))
        else:
            obj.pop("data")
    return obj


def _json_value(draw, name: str, schema: dict[str, Any], components: dict[str, Any]) -> Any:
    if schema.get("$ref") == "#/components/schemas/Tensor":
        return draw(json_tensor(name))
    kind = schema.get("type")
    if kind == "array":
        item = schema.get("items", {})
        if name == "track_ids":
            return draw(st.lists(st.one_of(st.text(max_size=40), st.sampled_from(["0" * 32, "a" * 100])), max_size=4))
        return draw(st.lists(numbers if item.get("type") in ("integer", "number") else json_leaf, max_size=4))
    if kind == "string":
        if schema.get("format") == "byte":
            return base64.b64encode(draw(st.binary(max_size=64))).decode()
        return draw(st.one_of(st.text(max_size=40), st.sampled_from(["..", "a/..", "x" * 300, "\ud800.wav", "a\x00.wav", "../../etc/passwd", "mBR0.wav", "float16", "float32"])))
    if kind == "boolean":
        return draw(st.booleans())
    if kind in ("integer", "number"):
        return draw(numbers)
    return draw(json_any)


@st.composite
def coherent(draw, schema_name: str) -> dict[str, Any]:
    """Values of a request that should be served (fields agreeing on N and shapes), for the
    mutations to start from, so that the fuzzing also reaches the flow backend and the encoders."""
    n = draw(st.integers(1, 3))
    size = draw(st.sampled_from([(16, 16), (24, 40), (8, 40), (12, 12), (32, 16), (15, 64), (64, 8)]))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    frames = lambda: rng.integers(0, 256, (n, *size, 3)).astype(np.uint8)  # noqa: E731
    if schema_name == "FlowRequest":
        return {"frames_a": frames(), "frames_b": frames(), "dtype": draw(st.sampled_from(["float32", "float16", ""]))}
    if schema_name == "TrackUpload":
        rate = draw(st.sampled_from([8000, 22050, 30720]))
        seconds = draw(st.sampled_from([0.5, 1.5, 2.0]))
        t = np.arange(int(rate * seconds)) / rate
        out = io.BytesIO()
        import soundfile as sf

        sf.write(out, (0.3 * np.sin(2 * np.pi * 440 * t) * (np.sin(2 * np.pi * 2 * t) > 0)).astype(np.float32), rate, format="WAV")
        return {"audio": out.getvalue(), "filename": draw(st.sampled_from(["mBR0.wav", "song.wav", "a/b/mPO1.wav", "noext"]))}
    if schema_name == "StreamRequest":
        # Stream ids reused across requests: some steps find their stream, most give the previous frame.
        values: dict[str, Any] = {"stream_ids": [f"fuzz-{draw(st.integers(0, 3))}-{i}" for i in range(n)], "frames": frames()}
        if draw(st.booleans()):
            values.update(previous=frames(), previous_rows=np.arange(n, dtype=np.int64))
    else:
        values = {"return_embeddings": draw(st.booleans())}
        if draw(st.booleans()):
            values.update(frames_a=frames(), frames_b=frames())
        else:
            scale = draw(st.sampled_from([1.0, 100.0, 1e5]))
            values["flows"] = (rng.standard_normal((n, 2, *size)) * scale).astype(draw(st.sampled_from(["float32", "float16", "float64"])))
    if draw(st.booleans()):
        values["windows"] = rng.standard_normal((n, 121, 35)).astype(np.float32)
    else:
        values.update(track_ids=[draw(st.sampled_from(["0" * 32, "nope"]))] * n, track_frames=np.arange(n, dtype=np.int64))
    return values


@st.composite
def json_body(draw, schema_name: str, components: dict[str, Any]) -> bytes:
    """A JSON object of the message's fields (a random subset), each valid or mutated; or a
    request that should be served, with one field mutated or none."""
    if schema_name in MESSAGES and draw(st.booleans()):
        obj = codec.values_to_json(draw(coherent(schema_name)), MESSAGES[schema_name])
        if obj and draw(st.booleans()):
            name = draw(st.sampled_from(sorted(obj)))
            obj[name] = draw(json_any) if draw(st.booleans()) else _json_value(draw, name, components[schema_name]["properties"][name], components)
        return json.dumps(obj).encode()
    schema = components[schema_name]
    names = list(schema["properties"])
    chosen = draw(st.lists(st.sampled_from(names), unique=True, max_size=len(names)))
    obj: dict[str, Any] = {}
    for name in chosen:
        if draw(st.integers(0, 9)) == 0:
            obj[name] = draw(json_any)
        else:
            obj[name] = _json_value(draw, name, schema["properties"][name], components)
    if draw(st.integers(0, 14)) == 0:
        obj[draw(st.text(max_size=8))] = draw(json_leaf)
    shape = draw(st.sampled_from(["object", "object", "object", "object", "wrapped", "deep", "top-level"]))
    text = json.dumps(obj)
    if shape == "wrapped":
        text = json.dumps([obj])
    elif shape == "deep":
        depth = draw(st.sampled_from([50, 1000, 100_000]))
        text = "[" * depth + "]" * depth
    elif shape == "top-level":
        text = json.dumps(draw(json_leaf))
    return text.encode()


@st.composite
def protobuf_body(draw, schema_name: str) -> bytes:
    """A serialised message with tensors of drawn shapes (valid or not), or random bytes."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.binary(max_size=200))
    cls = MESSAGES[schema_name]
    if draw(st.booleans()):
        return codec.values_to_message(draw(coherent(schema_name)), cls).SerializeToString()
    msg = cls()
    for fd in cls.DESCRIPTOR.fields:
        if draw(st.booleans()):
            continue
        if fd.message_type is common_pb2.Tensor.DESCRIPTOR:
            target = getattr(msg, fd.name)
            array = draw(good_tensor(SHAPES.get(fd.name, SHAPES["flows"])))
            codec.tensor_to_proto(array, target)
            if draw(st.integers(0, 3)) == 0:
                target.shape[:] = draw(st.lists(st.sampled_from([0, 1, 2, 3, 2**31, 2**40, 2**62]), max_size=5))
            if draw(st.integers(0, 5)) == 0:
                target.dtype = draw(st.sampled_from(["", "bool", "float128", "uint8 ", "int64"]))
            if draw(st.integers(0, 5)) == 0:
                target.data = target.data[: draw(st.integers(0, len(target.data)))]
        elif fd.type == fd.TYPE_STRING:
            value = draw(st.text(max_size=30))
            try:
                getattr(msg, fd.name).append(value) if fd.is_repeated else setattr(msg, fd.name, value)
            except (ValueError, UnicodeEncodeError):  # protobuf refuses lone surrogates itself
                pass
        elif fd.type == fd.TYPE_BYTES:
            setattr(msg, fd.name, draw(st.binary(max_size=200)))
        elif fd.type == fd.TYPE_INT64:
            values = draw(st.lists(st.integers(-(2**63), 2**63 - 1), max_size=4))
            getattr(msg, fd.name).extend(values) if fd.is_repeated else setattr(msg, fd.name, values[0] if values else 0)
        elif fd.type == fd.TYPE_BOOL:
            setattr(msg, fd.name, draw(st.booleans()))
    body = msg.SerializeToString()
    if draw(st.integers(0, 5)) == 0 and body:
        cut = draw(st.integers(0, len(body)))
        body = body[:cut] + draw(st.binary(max_size=8))
    return body


def wav_header(rate: int, channels: int, bits: int, frames: int, declared: int | None = None) -> bytes:
    """A PCM wav of silence whose data chunk may declare another length than it has."""
    data = bytes(frames * channels * (bits // 8))
    size = len(data) if declared is None else declared
    fmt = struct.pack("<4sIHHIIHH", b"fmt ", 16, 1, channels, rate, min(rate * channels * bits // 8, 2**32 - 1), channels * bits // 8, bits)
    return b"RIFF" + struct.pack("<I", min(4 + len(fmt) + 8 + size, 2**32 - 1)) + b"WAVE" + fmt + b"data" + struct.pack("<I", size) + data


@st.composite
def audio_body(draw) -> bytes:
    kind = draw(st.sampled_from(["random", "header", "truncated", "real"]))
    if kind == "real":
        return draw(coherent("TrackUpload"))["audio"]
    if kind == "random":
        return draw(st.binary(min_size=0, max_size=300))
    rate = draw(st.sampled_from([1, 100, 4000, 8000, 44100, 384000, 400000, 2**31 - 1]))
    body = wav_header(rate, draw(st.sampled_from([1, 2, 64])), draw(st.sampled_from([8, 16, 32])), draw(st.integers(0, 2000)), draw(st.sampled_from([None, 0, 2**31 - 1000])))
    if kind == "truncated":
        body = body[: draw(st.integers(0, len(body)))]
    return body


@st.composite
def request_for(draw, operations: list[tuple[str, str, dict[str, Any]]], components: dict[str, Any]) -> Request:
    method, path, op = draw(st.sampled_from(operations))
    params: dict[str, str] = {}
    for parameter in op.get("parameters", []):
        if parameter["in"] == "query" and draw(st.booleans()):
            params[parameter["name"]] = draw(st.one_of(st.text(max_size=30), st.sampled_from(["true", "false", "1", "..", "a/..", "x" * 300])))
        if parameter["in"] == "path":
            path = path.replace("{" + parameter["name"] + "}", draw(st.sampled_from(["0" * 32, "nope", "..", "%2e%2e", "a" * 300, "x%00y"])))
    body = op.get("requestBody", {}).get("content", {})
    if not body:
        return Request(method, path, params=params, kind="no body")
    media = draw(st.sampled_from(sorted(body)))
    schema_ref = body.get(codec.JSON, {}).get("schema", {}).get("$ref", "")
    schema_name = schema_ref.rsplit("/", 1)[-1]
    if media == codec.JSON:
        return Request(method, path, draw(json_body(schema_name, components)), media, params, "json")
    if media == codec.PROTOBUF:
        return Request(method, path, draw(protobuf_body(schema_name)), media, params, "protobuf")
    return Request(method, path, draw(audio_body()), media, params, "audio")


def operations_of(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return sorted((method.upper(), path, op) for path, ops in spec["paths"].items() for method, op in ops.items())


# --- checks ---------------------------------------------------------------------------------


def problems_of(spec: dict[str, Any], request: Request, response: httpx.Response) -> list[str]:
    """What is wrong with ``response`` against the document: a 5xx, an undocumented status or media type."""
    out = []
    op = spec["paths"].get(_template(spec, request.path), {}).get(request.method.lower(), {})
    if response.status_code >= 500:
        out.append(f"HTTP {response.status_code}: {response.text[:200]}")
    documented = op.get("responses", {})
    answer = documented.get(str(response.status_code))
    if answer is None:
        out.append(f"HTTP {response.status_code} not documented for {request.method} {request.path}")
    else:
        media = codec.media_type(response.headers.get("content-type"))
        allowed = set(answer.get("content", {}))
        if allowed and media not in allowed and not (media == "text/plain" and any(m.startswith("text/") for m in allowed)):
            out.append(f"HTTP {response.status_code} answered {media}, documented {sorted(allowed)}")
        if response.status_code >= 400 and media == codec.JSON:
            try:
                error = response.json()
                if set(error) != {"status", "message"} or error["status"] != response.status_code:
                    out.append(f"error body is not a flowdance.Error: {response.text[:200]}")
            except ValueError:
                out.append(f"error body is not JSON: {response.text[:200]}")
    return out


def _template(spec: dict[str, Any], path: str) -> str:
    if path in spec["paths"]:
        return path
    for template in spec["paths"]:
        if "{" in template and path.startswith(template.split("{", 1)[0]):
            return template
    return path


@dataclass
class Tally:
    requests: int = 0
    by_status: Counter = field(default_factory=Counter)
    problems: list[str] = field(default_factory=list)
    crashes: int = 0
    seconds: float = 0.0


def send(http: httpx.Client, request: Request) -> httpx.Response:
    headers = {"Content-Type": request.content_type} if request.content_type else {}
    return http.request(request.method, request.path, content=request.content, params=request.params, headers=headers, timeout=REQUEST_TIMEOUT_S)


def fuzz(url: str, examples: int, alive: Callable[[], bool], seed_note: str = "") -> Tally:
    """``examples`` requests drawn from the service's /openapi.json; ``alive`` tells whether the
    service process still runs (a request that kills it counts as a crash)."""
    spec = httpx.get(f"{url}/openapi.json", timeout=10).json()
    components = spec["components"]["schemas"]
    # The /v2 routes speak the Open Inference Protocol (errors {"error"}, bad input 400), not the
    # flowdance messages these strategies draw; tests/services/reward/test_v2.py has their hostile cases.
    operations = [op for op in operations_of(spec) if op[1] != "/openapi.json" and not op[1].startswith("/v2")]
    tally = Tally()
    started = time.monotonic()
    with httpx.Client(base_url=url) as http:

        @settings(max_examples=examples, derandomize=True, database=None, deadline=None, suppress_health_check=list(HealthCheck), phases=["generate"])
        @given(request_for(operations, components))
        def one(request: Request) -> None:
            tally.requests += 1
            try:
                response = send(http, request)
            except httpx.TransportError as exc:
                if not alive():
                    tally.crashes += 1
                    raise BenchError(f"the service died on {request.describe()}") from exc
                tally.problems.append(f"{request.describe()}: {type(exc).__name__}: {exc}")
                return
            tally.by_status[response.status_code] += 1
            tally.problems.extend(f"{request.describe()}: {p}" for p in problems_of(spec, request, response))

        one()
    tally.seconds = time.monotonic() - started
    return tally


# --- the hand-made cases of issue 20 --------------------------------------------------------


def _frames(height: int, width: int) -> bytes:
    frames = codec.tensor_to_json(np.zeros((1, height, width, 3), np.uint8))
    return json.dumps({"frames_a": frames, "frames_b": frames, "windows": codec.tensor_to_json(np.zeros((1, 121, 35), np.float32))}).encode()


def _flow_frames(height: int, width: int) -> bytes:
    frames = codec.tensor_to_json(np.zeros((1, height, width, 3), np.uint8))
    return json.dumps({"frames_a": frames, "frames_b": frames}).encode()


def _flows(value: float, dtype: str) -> bytes:
    request = reward_pb2.RewardRequest()
    codec.tensor_to_proto(np.full((1, 2, 16, 16), value, dtype), request.flows)
    codec.tensor_to_proto(np.zeros((1, 121, 35), np.float32), request.windows)
    return request.SerializeToString()


def _upload(name: str) -> bytes:
    return json.dumps({"audio": base64.b64encode(wav_header(8000, 1, 16, 16000)).decode(), "filename": name}).encode()


def _flac_of_silence(seconds: float) -> bytes:
    import soundfile as sf

    out = io.BytesIO()
    sf.write(out, np.zeros(int(8000 * seconds), np.float32), 8000, format="FLAC")
    return out.getvalue()


def hostile_requests(service: str) -> list[Request]:
    """Every case issue 20 lists, as requests to ``service`` ("reward" or "flow")."""
    J = codec.JSON
    if service == "flow":
        return [Request("POST", "/flow", _flow_frames(h, w), J, kind=f"frames {h}x{w}") for h, w in [(8, 40), (15, 64), (11, 300), (4, 4), (8, 11), (12, 4000)]]
    cases = [Request("POST", "/reward", _frames(h, w), J, kind=f"frames {h}x{w}") for h, w in [(8, 40), (15, 64), (11, 300), (4, 4), (8, 11), (12, 4000)]]
    cases += [Request("POST", "/reward", _flows(v, d), codec.PROTOBUF, kind=f"flows {v:g} {d}") for v, d in [(3e38, "float32"), (1e300, "float64")]]
    cases += [
        Request("POST", "/reward", json.dumps({"flows": {"dtype": "float64", "shape": [1, 2, 16, 16], "data": [1e300] * 512}, "windows": codec.tensor_to_json(np.zeros((1, 121, 35), np.float32))}).encode(), J, kind="json 1e300"),
        Request("POST", "/reward", b'{"track_ids": ["a"], "track_frames": [' + str(2**64).encode() + b"]}", J, kind="int beyond int64"),
        Request("POST", "/reward", b'{"track_ids": ["a"], "track_frames": [' + b"9" * 5000 + b"]}", J, kind="5000 digits"),
        Request("POST", "/reward", b"[" * 100_000 + b"]" * 100_000, J, kind="nesting 100000"),
    ]
    overflow = reward_pb2.RewardRequest()
    overflow.flows.dtype = "float32"
    overflow.flows.shape[:] = [2**62, 2**62, 0]
    cases.append(Request("POST", "/reward", overflow.SerializeToString(), codec.PROTOBUF, kind="shape product overflow"))
    cases += [Request("POST", "/tracks", _upload(name), J, kind=f"filename {name[:12]!r}") for name in ["..", "a/..", "a\x00b.wav", "x" * 300 + ".wav", "\ud800.wav"]]
    cases.append(Request("POST", "/tracks", wav_header(1, 1, 16, 600), "audio/wav", {"filename": "tiny.wav"}, kind="1 Hz wav"))
    cases.append(Request("POST", "/tracks", _flac_of_silence(700), "audio/flac", {"filename": "long.flac"}, kind="700 s flac"))
    cases += [Request("GET", "/openapi.json", kind="openapi"), Request("GET", "/readyz", kind="readyz"), Request("GET", "/metrics", kind="metrics")]
    return cases


def run_hostile(url: str, service: str, alive: Callable[[], bool]) -> list[tuple[str, int, str]]:
    rows = []
    with httpx.Client(base_url=url) as http:
        for request in hostile_requests(service):
            try:
                response = send(http, request)
                rows.append((request.kind, response.status_code, response.text[:90].replace("|", "/")))
            except httpx.TransportError as exc:
                rows.append((request.kind, -1, f"{'service died' if not alive() else type(exc).__name__}"))
    return rows


# --- the CLI --------------------------------------------------------------------------------


@dataclass(frozen=True)
class FuzzConfig:
    examples: int = 5000
    model_dir: str | None = None


def run(config: FuzzConfig, out: Path | None, command: str) -> None:
    machine = machine_info()
    sections = [report_header("Fuzzing the services from their OpenAPI documents", command, config, machine)]
    summary = []
    failed = False
    with tempfile.TemporaryDirectory(prefix="flowdance-fuzz-") as work:
        folder = Path(work)
        model = ensure_model(Path(config.model_dir) if config.model_dir else None, folder)
        services = [
            ("reward (in-process DIS)", "services.reward", {"model_dir": str(model), "ort_intra_op_threads": 1, "track_store": str(folder / "store")}, "reward"),
            ("flow", "services.flow", {}, "flow"),
        ]
        for label, module, service_settings, kind in services:
            process = ServiceProcess(module, service_settings, folder / f"{kind}.log", env={"FLOWDANCE_CACHE_DIR": str(folder / "cache"), "OMP_NUM_THREADS": "1"})
            with process as url:
                alive = lambda: process._process is not None and process._process.poll() is None  # noqa: E731
                tally = fuzz(url, config.examples, alive)
                hostile = run_hostile(url, kind, alive)
                still = alive()
            fives = sum(n for status, n in tally.by_status.items() if status >= 500) + sum(1 for _, s, _ in hostile if s >= 500)
            crashes = tally.crashes + sum(1 for _, s, _ in hostile if s == -1) + (0 if still else 1)
            failed |= bool(fives or crashes or tally.problems)
            statuses = ", ".join(f"{s}: {n}" for s, n in sorted(tally.by_status.items()))
            summary.append((label, tally.requests, f"{tally.seconds:.0f}", statuses, fives, crashes, len(tally.problems), len(hostile)))
            sections.append(f"### {label}: the hand-made cases\n\n" + markdown_table(["case", "status", "answer (start)"], hostile))
            if tally.problems:
                sections.append(f"### {label}: problems\n\n" + "\n".join(f"- {p}" for p in tally.problems[:50]) + "\n")
    table = markdown_table(["service", "fuzzed requests", "s", "statuses", "answers >= 500", "crashes", "undocumented answers", "hand-made cases"], summary)
    write_report("\n".join([sections[0], "### Summary\n", table, *sections[1:]]), out, config, machine, command)
    if failed:
        raise BenchError("some answers were >= 500, undocumented, or a service crashed (see the report)")


def parse_args(argv: Sequence[str] | None) -> tuple[FuzzConfig, Path | None]:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--examples", type=int, default=FuzzConfig.examples, help="fuzzed requests per service (default %(default)s)")
    parser.add_argument("--model-dir", help="exported model to serve (default: an untrained small export in a temp dir)")
    parser.add_argument("--quick", action="store_true", help="200 requests per service")
    parser.add_argument("--out", type=Path, help="also write the report here (and its config as .json)")
    args = parser.parse_args(argv)
    if args.examples < 1:
        parser.error("--examples must be at least 1")
    return FuzzConfig(examples=200 if args.quick else args.examples, model_dir=args.model_dir), args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
