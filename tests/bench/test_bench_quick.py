"""The benchmarks' building blocks against hand-worked values, their CLIs' errors, and each
benchmark's --quick mode run end to end in a subprocess (real services on loopback, a real
exported model), checking that the report has every row and column it promises.

The --quick runs take minutes on the shared 2-core machine (each starts real services), so they
are marked slow; the rest runs in seconds.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from bench.common import MetricsSnapshot, WindowTiming, agree, batcher_split, markdown_table, windows_until_stable

REPO = Path(__file__).resolve().parents[2]
BENCHES = ("bench.reward_load", "bench.flow", "bench.env_steps", "bench.train_steps", "bench.reward_train", "bench.ray_serve")


def _run(module: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def tables(markdown: str) -> list[list[dict[str, str]]]:
    """Every markdown table of the report, as rows of {header: cell}."""
    found, lines = [], markdown.splitlines()
    for i, line in enumerate(lines[:-1]):
        if line.startswith("| ") and re.fullmatch(r"\|(---\|)+", lines[i + 1]) and (i == 0 or not lines[i - 1].startswith("|")):
            headers = [cell.strip() for cell in line.strip("|").split("|")]
            rows = []
            for body in lines[i + 2 :]:
                if not body.startswith("|"):
                    break
                cells = [cell.strip() for cell in body.strip("|").split("|")]
                assert len(cells) == len(headers), body
                rows.append(dict(zip(headers, cells)))
            found.append(rows)
    return found


# --- building blocks ------------------------------------------------------------------------


def test_agree_within_tolerance_of_the_mean():
    assert agree([100.0, 105.0, 95.0], 0.10)  # mean 100, farthest 5 %
    assert not agree([100.0, 120.0, 95.0], 0.10)  # mean 105, 120 is 14 % above it
    assert not agree([0.0, 0.0, 0.0], 0.10)


def test_windows_until_stable_discards_warm_up_and_stops_at_three_that_agree():
    script = iter([1000.0, 50.0, 100.0, 104.0, 98.0, 500.0])  # warm-up first; the last is never asked for
    asked = []

    def window(seconds: float) -> float:
        asked.append(seconds)
        return next(script)

    result = windows_until_stable(window, WindowTiming(window_s=2.0, warmup_s=0.5, max_windows=8))
    assert asked == [0.5, 2.0, 2.0, 2.0, 2.0]
    assert result.stable and result.rates == (50.0, 100.0, 104.0, 98.0)
    assert result.rate == pytest.approx((100 + 104 + 98) / 3)


def test_windows_until_stable_gives_up_at_the_cap():
    rates = iter([0.0, 10.0, 20.0, 40.0, 80.0, 160.0])
    result = windows_until_stable(lambda s: next(rates), WindowTiming(window_s=1.0, warmup_s=0.0, max_windows=4))
    assert not result.stable and result.rates == (10.0, 20.0, 40.0, 80.0)
    assert result.describe() == "4 (not stable)"


def test_markdown_table():
    assert markdown_table(["a", "b"], [[1, "x"], [2.5, "y"]]) == "| a | b |\n|---|---|\n| 1 | x |\n| 2.5 | y |\n"
    with pytest.raises(ValueError, match="2 headers"):
        markdown_table(["a", "b"], [[1]])


def test_batcher_split_from_metric_deltas():
    def sample(name, value, model="flow_encoder"):
        return (name, (("model", model),)), value

    before = MetricsSnapshot(dict([sample("flowdance_items_total", 100.0), sample("flowdance_queue_duration_seconds_sum", 1.0)]))
    after = MetricsSnapshot(dict([
        sample("flowdance_items_total", 112.0),
        sample("flowdance_queue_duration_seconds_sum", 1.03),
        sample("flowdance_queue_duration_seconds_count", 3.0),
        sample("flowdance_compute_duration_seconds_sum", 0.05),
        sample("flowdance_compute_duration_seconds_count", 2.0),
        sample("flowdance_items_total", 7.0, model="music_encoder"),
    ]))
    split = batcher_split(after.minus(before), "flow_encoder")
    # 12 items in 2 executions; 30 ms of queueing over 3 jobs; 50 ms of compute over 2 executions.
    assert split.items_per_execution == pytest.approx(6.0)
    assert split.queue_ms_per_job == pytest.approx(10.0)
    assert split.compute_ms_per_execution == pytest.approx(25.0)
    assert batcher_split(after.minus(before), "flow").executions == 0


def test_service_cpu_per_request_from_a_real_services_metrics():
    """The service's own /metrics (ProcessCollector) against hand-made deltas: 3 s of CPU over 1,000
    requests is 3 ms each; 1.2 s of it in two batchers' model runs leaves 1.8 ms outside them."""
    from bench.common import service_cpu_ms_per_request
    from services.common.metrics import ServiceMetrics

    metrics = ServiceMetrics()
    text = metrics.response().body.decode()
    assert "process_cpu_seconds_total" in text  # what the bench reads, from the real registry

    def endpoint(name, value):
        return (name, (("endpoint", "/reward"),)), value

    def model(value, name):
        return ("flowdance_compute_duration_seconds_sum", (("model", name),)), value

    delta = MetricsSnapshot(dict([
        endpoint("flowdance_request_duration_seconds_count", 1000.0),
        (("process_cpu_seconds_total", ()), 3.0),
        model(1.0, "flow_encoder"),
        model(0.2, "music_encoder"),
    ]))
    assert service_cpu_ms_per_request(delta, "/reward") == pytest.approx((3.0, 1.8))
    assert service_cpu_ms_per_request(delta, "/streams") == (0.0, 0.0)


# --- command lines --------------------------------------------------------------------------


@pytest.mark.parametrize("module", BENCHES)
def test_help_documents_every_flag(module):
    done = _run(module, "--help", timeout=120)
    assert done.returncode == 0, done.stderr
    source = (REPO / (module.replace(".", "/") + ".py")).read_text()
    flags = set(re.findall(r'add_argument\(\s*"(--[a-z0-9-]+)"', source))
    assert flags and all(flag in done.stdout for flag in flags), flags - set(re.findall(r"--[a-z0-9-]+", done.stdout))


@pytest.mark.parametrize("module,args,message", [
    ("bench.reward_load", ["--concurrency", "0,2"], "--concurrency"),
    ("bench.reward_load", ["--tolerance", "1.5"], "--tolerance"),
    ("bench.reward_load", ["--ticket-grace-ms", "-5"], "--ticket-grace-ms"),
    ("bench.overload", ["--ticket-grace-ms", "-5"], "--ticket-grace-ms"),
    ("bench.flow", ["--presets", "slow"], "--presets"),
    ("bench.env_steps", ["--agents", "hopper"], "--agents"),
    ("bench.train_steps", ["--variants", "1x0"], "--variants"),
    ("bench.train_steps", ["--variants", "1x1x"], "--variants"),
    ("bench.train_steps", ["--variants", "1x1o/0"], "--variants"),
    ("bench.train_steps", ["--rollouts", "1"], "--rollouts"),
    ("bench.train_steps", ["--net-archs", "64x0"], "--net-archs"),
    ("bench.reward_train", ["--variants", "2x"], "--variants"),
    ("bench.reward_train", ["--steps", "0"], "--steps"),
    ("bench.ray_serve", ["--replicas", "0"], "--replicas"),
    ("bench.ray_serve", ["--ingress", "nginx"], "--ingress"),
])
def test_bad_flags_are_refused_in_words(module, args, message):
    done = _run(module, *args, timeout=120)
    assert done.returncode == 2
    assert message in done.stderr and "Traceback" not in done.stderr


def test_missing_model_is_a_clear_error(tmp_path):
    done = _run("bench.reward_load", "--quick", "--model-dir", str(tmp_path), timeout=120)
    assert done.returncode == 1
    assert "lacks flow_encoder.onnx, music_encoder.onnx" in done.stderr and "Traceback" not in done.stderr


# --- --quick end to end ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("model")
    done = _run("dance.reward.export", "--config", "small", "--untrained", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out


def _quick(module: str, model_dir: Path | None, out: Path, *extra: str) -> tuple[list[list[dict[str, str]]], dict]:
    args = ["--quick", "--out", str(out), *extra] + (["--model-dir", str(model_dir)] if model_dir else [])
    done = _run(module, *args)
    assert done.returncode == 0, done.stderr[-3000:]
    text = out.read_text()
    assert done.stdout.strip().startswith(text.strip()[:200])
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["config"]["quick"] is True and "cpu" in record["machine"]
    return tables(text), record


def _positive(cell: str) -> float:
    value = float(cell)
    assert value > 0, cell
    return value


@pytest.mark.slow
@pytest.mark.e2e
def test_reward_load_quick(model_dir, tmp_path):
    found, _ = _quick("bench.reward_load", model_dir, tmp_path / "reward_load.md")
    sweep, variants, limits, preprocessing = found
    assert [(r["clients"], r["items/req"]) for r in sweep] == [("1", "1"), ("16", "1"), ("1", "8"), ("16", "8")]
    assert [(r["variant"], r["wire"], r["clients"]) for r in variants] == [
        ("batching off", "protobuf", "16"),
        ("batching off over a WebSocket", "protobuf", "16"),
        ("flows over a WebSocket", "protobuf", "16"),
        ("flows over a WebSocket", "protobuf", "16"),
        ("frame streams over a WebSocket", "protobuf", "16"),
        ("frame streams over a WebSocket", "protobuf", "16"),
        ("frames input", "protobuf", "16"),
        ("window reference", "protobuf", "16"),
        ("protobuf frames 128px", "protobuf", "1"),
        ("json frames 128px", "json", "1"),
    ]
    for row in sweep + variants:
        for column in ("req/s", "items/s", "p50 ms", "p99 ms", "limit items/s", "service/limit", "server ms/req"):
            _positive(row[column])
        assert row["errors"] == "0"
        assert float(row["p99 ms"]) >= float(row["p90 ms"]) >= float(row["p50 ms"])
    by_case = {(r["variant"], r["clients"], r["items/req"]): r for r in sweep + variants}
    # One client with one item at a time: the batcher can only ever form batches of one.
    assert float(by_case[("sweep", "1", "1")]["formed batch"]) == 1.0
    for variant in ("batching off", "batching off over a WebSocket"):
        assert float(by_case[(variant, "16", "1")]["formed batch"]) == 1.0
    # Track references never run the music encoder; windows always do.
    assert float(by_case[("sweep", "16", "8")]["music enc ms/req"]) == 0.0
    assert float(by_case[("window reference", "16", "4")]["music enc ms/req"]) > 0.0
    assert float(by_case[("frames input", "16", "4")]["flow ms/req"]) > 0.0
    # A stream's step runs DIS in the service too, and its server clock is the WebSocket's.
    for items in ("1", "8"):
        streamed = by_case[("frame streams over a WebSocket", "16", items)]
        assert streamed["motion"] == "streams 64px" and float(streamed["flow ms/req"]) > 0.0
        _positive(streamed["server ms/req"])
        # Flows over /reward/ws: no DIS, and the server clock is that WebSocket's.
        socket = by_case[("flows over a WebSocket", "16", items)]
        assert socket["motion"] == "flow 64px" and float(socket["flow ms/req"]) == 0.0
        _positive(socket["server ms/req"])
    assert {r["models"].split(" (")[0] for r in limits} >= {"flow encoder", "flow encoder + music encoder", "DIS + flow encoder"}
    assert {r["flow size"] for r in preprocessing} == {"64px", "128px"}
    report = (tmp_path / "reward_load.md").read_text()
    assert "flows/s (the machine's reference figure)" in report
    # Issue 18's bars: one item per request >= 0.5 of the limit, eight >= 0.9, on both transports.
    for over in ("POST /reward", "/reward/ws"):
        assert re.search(rf"16 clients x 1 item\(s\) over {over}: .* ratio [0-9.]+ \(target >= 0\.5\) \*\*(met|missed)", report)
        assert re.search(rf"16 clients x 8 item\(s\) over {over}: .* ratio [0-9.]+ \(target >= 0\.9\) \*\*(met|missed)", report)


@pytest.mark.slow
@pytest.mark.e2e
def test_flow_quick(tmp_path):
    (rows,), _ = _quick("bench.flow", None, tmp_path / "flow.md")
    assert [(r["backend"], r["size"]) for r in rows] == [("dis ultrafast", "64x64"), ("dis medium", "64x64")]
    for row in rows:
        pairs = _positive(row["in-process pairs/s"])
        assert float(row["in-process ms/pair"]) == pytest.approx(1e3 / pairs, rel=0.01, abs=0.01)
        _positive(row["service pairs/s"])
        _positive(row["flow compute ms/pair"])


@pytest.mark.slow
@pytest.mark.e2e
def test_env_steps_quick(model_dir, tmp_path):
    (rows,), _ = _quick("bench.env_steps", model_dir, tmp_path / "env_steps.md")
    assert [(r["agent"], r["mode"]) for r in rows] == [
        ("cartpole", "simulator alone"),
        ("cartpole", "in-process reward"),
        ("cartpole", "services: reward, frame streams over a WebSocket"),
        ("cartpole", "services: reward, frame streams over HTTP"),
        ("cartpole", "services: reward, frame pairs"),
        ("cartpole", "services: flow + reward"),
    ]
    alone = _positive(rows[0]["env steps/s"])
    for row in rows[1:]:
        # Adding a reward to every step can only cost time.
        assert 0 < float(row["env steps/s"]) < alone
    assert "flows/s (the machine's reference figure)" in (tmp_path / "env_steps.md").read_text()


@pytest.mark.slow
@pytest.mark.e2e
def test_train_steps_quick(model_dir, tmp_path):
    (rows,), record = _quick("bench.train_steps", model_dir, tmp_path / "train_steps.md", "--services", "--net-archs", "default,16x16")
    socket, http, waited, overlapped = "the reward service (/streams/ws)", "the reward service (POST /streams)", "waited for", "overlapped"
    from dance import usable_cores

    cores = f"{usable_cores()} (default)"
    variants = [("1", "1", "1", waited), ("1", "1", "1", overlapped), ("1", cores, "1", waited), ("1", cores, "1", overlapped), ("1", cores, "2", overlapped)]
    default, small = "256x256 (train's default)", "16x16"
    assert [(r["torch threads"], r["update threads"], r["reward threads"], r["each step's reward"], r["policy MLP"]) for r in rows] == [
        *((*v, default) for v in variants), *((*v, small) for v in variants),
        ("1", cores, socket, waited, default), ("1", cores, socket, overlapped, default), ("1", cores, http, waited, default), ("1", cores, http, overlapped, default)]
    base = _positive(rows[0]["env steps/s"])
    for row in rows:
        assert float(row[f"vs torch 1 / update 1 / reward 1 / waited for, {default}"]) == pytest.approx(_positive(row["env steps/s"]) / base, abs=0.01)
    text = (tmp_path / "train_steps.md").read_text()
    reference = float(re.search(r"one thread: (\d+) flows/s \(the machine's reference figure\)", text).group(1))
    per_env_step_ms, bound = (float(v) for v in re.search(r"([\d.]+) ms of CPU an env step\. .* at most ([\d.]+) env steps/s", text).groups())
    # Each core's 1,000 ms a second over the CPU milliseconds of one env step's reward.
    assert bound == pytest.approx(usable_cores() * 1000 / per_env_step_ms, rel=0.02)
    # A second method: the flow encoder alone, at batch 8 (the reference), costs less a flow than
    # it does at batch 2, and DIS and the cosine come on top.
    assert per_env_step_ms > 1000 / reference
    for row in rows:
        assert float(row["vs the reward alone's bound"]) == pytest.approx(_positive(row["env steps/s"]) / bound, abs=0.01)


def test_reward_train_quick(tmp_path):
    from dance.data import extract, synth

    corpus, store = tmp_path / "corpus", tmp_path / "store"
    assert synth.main(["--out", str(corpus), "--songs", "4", "--dancers", "1", "--seconds", "4", "--size", "64"]) == 0
    assert extract.main(["--corpus", str(corpus), "--out", str(store), "--test-fraction", "0.25"]) == 0
    (rows,), record = _quick("bench.reward_train", None, tmp_path / "reward_train.md", "--data", str(store), "--beside-busy")
    variants = (("1", "passive", "in turn"), ("2", "passive", "in turn"), ("2s", "spin (OpenMP's default)", "in turn"),
                ("2a", "passive", "ahead"))
    assert [(r["variant"], r["OpenMP wait"], r["next batch drawn"], r["beside"]) for r in rows] == [
        (*v, beside) for beside in ("none", "a busy core") for v in variants]
    base = _positive(rows[0]["ms a step (median of rounds)"])
    for row in rows:
        step_ms = _positive(row["ms a step (median of rounds)"])
        assert float(row["pairs/s"]) == pytest.approx(16 / (step_ms / 1000), rel=0.01)
        assert float(row["time vs 1 alone"]) == pytest.approx(step_ms / base, abs=0.01)
        if row["next batch drawn"] == "ahead":  # drawn during the update: no parts to time apart
            assert row["of it: drawing the batch, ms"] == row["forward, backward, update, ms"] == "-"
            continue
        # --quick times 2 steps in one round, whose median is their mean: the parts add up to it.
        parts = _positive(row["of it: drawing the batch, ms"]) + _positive(row["forward, backward, update, ms"])
        assert parts == pytest.approx(step_ms, rel=0.02, abs=0.15)
    assert record["config"]["batch_size"] == 16


def test_reward_train_names_a_missing_store(tmp_path):
    done = _run("bench.reward_train", "--quick", "--data", str(tmp_path / "nothing"), timeout=120)
    assert done.returncode == 1
    assert "no store at" in done.stderr and "make demo" in done.stderr and "Traceback" not in done.stderr


def test_overload_client_reads_the_status_and_retry_after_of_a_real_answer():
    """bench.overload's raw HTTP/1.1 client against a loopback server answering by hand: three
    answers on one keep-alive connection, each with a body it must read past."""
    import asyncio

    from bench.overload import _post

    answers = [
        b"HTTP/1.1 503 Service Unavailable\r\nRetry-After: 2\r\nContent-Length: 4\r\n\r\nbusy",
        b"HTTP/1.1 200 OK\r\ncontent-length: 3\r\n\r\nok!",
        b"HTTP/1.1 503 Service Unavailable\r\nRetry-After: 1\r\nretry-after-ms: 150\r\nRetry-Ticket: 12\r\nContent-Length: 4\r\n\r\nbusy",
    ]

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        for answer in answers:
            await reader.readuntil(b"\r\n\r\nxy")
            writer.write(answer)
            await writer.drain()
        writer.close()

    async def main() -> list[tuple[int, float | None, bytes | None]]:
        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        stream = await asyncio.open_connection("127.0.0.1", port)
        head = b"POST /reward HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\n"
        got = [await _post(stream, head, b"xy") for _ in answers]
        stream[1].close()
        server.close()
        return got

    # The third's finer hint wins over its whole second, as flowdance_client reads it; its ticket is read.
    assert asyncio.run(main()) == [(503, 2.0, None), (200, None, None), (503, 0.15, b"12")]
