"""What every benchmark shares: the machine header, markdown tables, services started as their own
processes on loopback, measurement windows repeated until they agree, and the closed-loop load
generator.

The load generator runs one thread per simulated client, each with its own keep-alive httpx
client (through `flowdance_client.clients`). The services run as separate processes
(`python -m services.…`), so the generator and the server do not share a GIL; they do share the
machine's cores, which is why every load table also reports the generator's own CPU time per
request.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

REPO = Path(__file__).resolve().parents[1]
READY_TIMEOUT_S = 180.0
READY_POLL_S = 0.2
STOP_TIMEOUT_S = 20.0
LOG_TAIL_CHARS = 3000
STABLE_WINDOWS = 3
WARMUP_TIMEOUT_S = 300.0
WINDOW_ROUND_TRIPS = 3


class BenchError(RuntimeError):
    """A benchmark cannot run (a service that does not start, every request failing): exit status 1."""


class BenchUsageError(BenchError):
    """Options that cannot make a benchmark, whatever the machine holds: exit status 2, as argparse's."""


# --- report ---------------------------------------------------------------------------------


def machine_info() -> dict[str, str]:
    """CPU model, cores, load, onnxruntime version and providers, Python, commit and date."""
    import onnxruntime as ort

    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {
        "cpu": model,
        "cores": f"{os.cpu_count()} logical, {usable} usable by this process",
        "load average at start (1/5/15 min)": " / ".join(f"{x:.2f}" for x in os.getloadavg()),
        "onnxruntime": f"{ort.__version__}, providers {', '.join(ort.get_available_providers())}",
        "python": f"{platform.python_version()} on {platform.platform()}",
        "commit": commit or "unknown",
        "date (UTC)": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
    }


def report_header(title: str, command: str, config: Any, machine: dict[str, str]) -> str:
    """Markdown: the title, the command that made the report, the machine and the configuration."""
    lines = [f"## {title}", "", f"Command: `{command}`", "", "Machine:", ""]
    lines += [f"- {key}: {value}" for key, value in machine.items()]
    lines += ["", "Configuration:", ""]
    lines += [f"- {key}: {value}" for key, value in asdict(config).items()]
    return "\n".join(lines) + "\n"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table; every row must have one cell per header."""
    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"row {row!r} has {len(row)} cells for {len(headers)} headers")
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def fmt(value: float | None, digits: int = 1) -> str:
    """A table cell: the number with ``digits`` decimals, or "-" where there is none."""
    if value is None or not np.isfinite(value):
        return "-"
    return f"{value:.{digits}f}"


def write_report(text: str, out: Path | None, config: Any, machine: dict[str, str], command: str) -> None:
    """Prints the report; with ``out`` also writes it there, and the config and machine as
    ``<out>.json`` beside it."""
    print(text)
    if out is None:
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    record = {"command": command, "config": asdict(config), "machine": machine}
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")


def command_line(prog: str, argv: Sequence[str] | None) -> str:
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join([prog, *args])


def run_cli(prog: str, body: Callable[[], None]) -> int:
    """Runs ``body``; a BenchError becomes one clear line on stderr and exit status 1 (2 for a
    BenchUsageError). SIGTERM
    unwinds like Ctrl-C, so the services this run started are stopped too."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        body()
    except BenchError as exc:
        sys.stderr.write(f"{prog}: error: {exc}\n")
        return 2 if isinstance(exc, BenchUsageError) else 1
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return 130
    return 0


def add_timing_flags(parser: argparse.ArgumentParser, defaults: WindowTiming) -> None:
    """--window-s, --warmup-s, --max-windows, --tolerance."""
    parser.add_argument("--window-s", type=float, default=defaults.window_s, help="measurement window, s (default %(default)s)")
    parser.add_argument("--warmup-s", type=float, default=defaults.warmup_s, help="warm-up before the first window, s (default %(default)s)")
    parser.add_argument("--max-windows", type=int, default=defaults.max_windows, help="cap on windows when they do not agree (default %(default)s)")
    parser.add_argument("--tolerance", type=float, default=defaults.tolerance, help="three windows agree when each is within this fraction of their mean (default %(default)s)")


def timing_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> WindowTiming:
    """The WindowTiming of the flags add_timing_flags added; a usage error when out of range."""
    if args.window_s <= 0 or args.warmup_s < 0 or args.max_windows < 1 or not 0 < args.tolerance < 1:
        parser.error("--window-s must be > 0, --warmup-s >= 0, --max-windows >= 1 and --tolerance between 0 and 1")
    return WindowTiming(args.window_s, args.warmup_s, args.max_windows, args.tolerance)


def bench_main(prog: str, parse_args: Callable[[Sequence[str] | None], tuple[Any, Path | None]], run: Callable[[Any, Path | None, str], Any], argv: Sequence[str] | None) -> int:
    """A benchmark's ``main``: parse, run, and turn BenchError into one line and exit status 1 (see `run_cli`)."""
    config, out = parse_args(argv)
    return run_cli(prog, lambda: run(config, out, command_line(prog, argv)))


def positive_ints(text: str) -> tuple[int, ...]:
    """An argparse type: "1,2,4" -> (1, 2, 4), all >= 1."""
    try:
        values = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 1,2,4, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected integers >= 1, got {text!r}")
    return values


# --- measurement windows --------------------------------------------------------------------


@dataclass(frozen=True)
class WindowTiming:
    """Warm-up, then fixed windows until the last three agree within ``tolerance`` (or ``max_windows``)."""

    window_s: float = 1.0
    warmup_s: float = 1.0
    max_windows: int = 8
    tolerance: float = 0.10


@dataclass(frozen=True)
class Stability:
    """Per-window rates; ``rate`` is the mean of the last three (all, when fewer were run)."""

    rates: tuple[float, ...]
    stable: bool

    @property
    def rate(self) -> float:
        return float(np.mean(self.rates[-STABLE_WINDOWS:]))

    def describe(self) -> str:
        return f"{len(self.rates)}" + ("" if self.stable else " (not stable)")


def agree(rates: Sequence[float], tolerance: float) -> bool:
    """Whether every rate is within ``tolerance`` (a fraction) of their mean."""
    mean = float(np.mean(rates))
    return mean > 0 and all(abs(r - mean) <= tolerance * mean for r in rates)


def windows_until_stable(measure_window: Callable[[float], float], timing: WindowTiming) -> Stability:
    """Calls ``measure_window(seconds)`` once for warm-up, then per window until the last three
    rates agree or ``timing.max_windows`` were measured."""
    measure_window(timing.warmup_s)
    rates: list[float] = []
    while True:
        rates.append(measure_window(timing.window_s))
        if len(rates) >= STABLE_WINDOWS and agree(rates[-STABLE_WINDOWS:], timing.tolerance):
            return Stability(tuple(rates), True)
        if len(rates) >= max(timing.max_windows, 1):
            return Stability(tuple(rates), False)


def in_process_rate(work: Callable[[], int], timing: WindowTiming) -> Stability:
    """Items per second of ``work()`` (which returns the items it did), called back to back."""

    def window(seconds: float) -> float:
        items, start = 0, time.perf_counter()
        while True:
            items += work()
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return items / elapsed

    return windows_until_stable(window, timing)


# --- services -------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServiceProcess:
    """``with ServiceProcess("services.reward", {"model_dir": d}, log) as url:`` runs the service
    as its own process on a free loopback port, with ``FLOWDANCE_<NAME>`` settings, until the
    block ends; ``env`` adds other environment variables. Raises BenchError with the end of its
    log when it does not get ready."""

    def __init__(self, module: str, settings: dict[str, Any], log_path: Path, env: dict[str, str] | None = None, ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        self.module = module
        self.settings = settings
        self.env = env or {}
        self.log_path = log_path
        self.ready_timeout_s = ready_timeout_s
        self.url = ""
        self._process: subprocess.Popen | None = None

    def __enter__(self) -> str:
        port = free_port()
        env = {**os.environ, **self.env}
        for name, value in {**self.settings, "log_level": "warning"}.items():
            env[f"FLOWDANCE_{name.upper()}"] = json.dumps(value) if isinstance(value, (dict, list, bool)) else str(value)
        self.url = f"http://127.0.0.1:{port}"
        with open(self.log_path, "wb") as log:
            self._process = subprocess.Popen([sys.executable, "-m", self.module, "--port", str(port)], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            self._wait_ready()
        except BaseException:
            self._stop()
            raise
        return self.url

    def __exit__(self, *exc_info: object) -> None:
        self._stop()

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        while True:
            if self._process.poll() is not None:
                raise BenchError(f"{self.module} exited with status {self._process.returncode} before it was ready; its log:\n{self._log_tail()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=5.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise BenchError(f"{self.module} was not ready after {self.ready_timeout_s:g} s; its log:\n{self._log_tail()}")
            time.sleep(READY_POLL_S)

    def _log_tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-LOG_TAIL_CHARS:]
        except OSError:
            return "(no log)"

    def _stop(self) -> None:
        if self._process is None:
            return
        self._process.terminate()
        try:
            self._process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._process = None


def ensure_model(model_dir: Path | None, workdir: Path) -> Path:
    """``model_dir`` when it holds both encoders, else an untrained ``small`` model exported into
    ``workdir`` (speed does not depend on training)."""
    if model_dir is not None:
        missing = [name for name in ("flow_encoder.onnx", "music_encoder.onnx") if not (model_dir / name).is_file()]
        if missing:
            raise BenchError(f"--model-dir {model_dir} lacks {', '.join(missing)}; export one with python -m dance.reward.export")
        return model_dir
    out = workdir / "model"
    done = subprocess.run(
        [sys.executable, "-m", "dance.reward.export", "--config", "small", "--untrained", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True,
    )
    if done.returncode != 0:
        raise BenchError(f"exporting the untrained small model failed:\n{(done.stdout + done.stderr)[-LOG_TAIL_CHARS:]}")
    return out


def write_song(folder: Path, seconds: float = 6.0) -> Path:
    """A synthetic 100 BPM song (named like AIST music, so it gets a tempo prior) to register."""
    from dance.data.synth_music import synth_track

    path = folder / "mPO2.wav"
    synth_track(path, bpm=100.0, genre="PO", seconds=seconds, seed=0)
    return path


def moving_frames(count: int, size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` pairs of smooth random RGB frames, the second shifted 2 px right and 1 px down:
    uint8 (count, size, size, 3) each. Textured, so a flow backend has real work to do."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (count, size, size, 3), dtype=np.uint8)
    frames_a = np.stack([cv2.GaussianBlur(frame, (5, 5), 1.5) for frame in noise])
    frames_b = np.roll(frames_a, shift=(1, 2), axis=(1, 2))
    return frames_a, np.ascontiguousarray(frames_b)


# --- /metrics -------------------------------------------------------------------------------


@dataclass(frozen=True)
class MetricsSnapshot:
    """The samples of one GET /metrics, by (sample name, sorted labels)."""

    samples: dict[tuple[str, tuple[tuple[str, str], ...]], float] = field(default_factory=dict)

    def value(self, name: str, **labels: str) -> float:
        return self.samples.get((name, tuple(sorted(labels.items()))), 0.0)

    def minus(self, earlier: MetricsSnapshot) -> MetricsSnapshot:
        return MetricsSnapshot({key: value - earlier.samples.get(key, 0.0) for key, value in self.samples.items()})


def scrape(url: str, client: httpx.Client | None = None) -> MetricsSnapshot:
    """GET ``url``/metrics, parsed."""
    response = (client or httpx).get(f"{url}/metrics", timeout=10.0)
    response.raise_for_status()
    samples = {}
    for family in text_string_to_metric_families(response.text):
        for sample in family.samples:
            samples[(sample.name, tuple(sorted(sample.labels.items())))] = float(sample.value)
    return MetricsSnapshot(samples)


@dataclass(frozen=True)
class BatcherSplit:
    """Where one model's time went over a measurement, from /metrics deltas."""

    executions: float
    items: float
    queue_ms_per_job: float
    compute_ms_per_execution: float
    compute_s: float

    @property
    def items_per_execution(self) -> float:
        return self.items / self.executions if self.executions else 0.0


def batcher_split(delta: MetricsSnapshot, model: str) -> BatcherSplit:
    """The split of the micro-batcher serving ``model`` (flow_encoder, music_encoder, flow)."""
    jobs = delta.value("flowdance_queue_duration_seconds_count", model=model)
    executions = delta.value("flowdance_compute_duration_seconds_count", model=model)
    compute = delta.value("flowdance_compute_duration_seconds_sum", model=model)
    return BatcherSplit(
        executions=executions,
        items=delta.value("flowdance_items_total", model=model),
        queue_ms_per_job=1e3 * delta.value("flowdance_queue_duration_seconds_sum", model=model) / jobs if jobs else 0.0,
        compute_ms_per_execution=1e3 * compute / executions if executions else 0.0,
        compute_s=compute,
    )


def server_ms_per_request(delta: MetricsSnapshot, endpoint: str) -> float:
    """Mean time the service spent answering one request at ``endpoint`` (its middleware's clock)."""
    count = delta.value("flowdance_request_duration_seconds_count", endpoint=endpoint)
    return 1e3 * delta.value("flowdance_request_duration_seconds_sum", endpoint=endpoint) / count if count else 0.0


def service_cpu_ms_per_request(delta: MetricsSnapshot, endpoint: str) -> tuple[float, float]:
    """CPU the service process spent per request at ``endpoint`` (its process_cpu_seconds_total,
    all threads), and of that what was not a batched model execution (each batcher runs its
    model on one thread, so its compute time is CPU time). Meaningful when ``endpoint`` is the
    only one under load."""
    count = delta.value("flowdance_request_duration_seconds_count", endpoint=endpoint)
    if not count:
        return 0.0, 0.0
    cpu = delta.value("process_cpu_seconds_total")
    models = sum(value for (name, _), value in delta.samples.items() if name == "flowdance_compute_duration_seconds_sum")
    return 1e3 * cpu / count, 1e3 * max(cpu - models, 0.0) / count


# --- closed-loop load -----------------------------------------------------------------------


@dataclass(frozen=True)
class LoadLevel:
    """One concurrency level: client-side throughput and latency over the measured windows, the
    service's /metrics deltas over the same windows, and the generator's own CPU per request."""

    concurrency: int
    items_per_request: int
    stability: Stability
    requests: int
    errors: int
    latency_ms: tuple[float, float, float]
    client_cpu_ms_per_request: float
    server: MetricsSnapshot

    @property
    def requests_per_s(self) -> float:
        return self.stability.rate

    @property
    def items_per_s(self) -> float:
        return self.stability.rate * self.items_per_request


def _client_loop(client: Any, request: Callable[[Any], None], stop: threading.Event, records: list, failures: list) -> None:
    while not stop.is_set():
        start = time.perf_counter()
        try:
            request(client)
            ok = True
        except Exception as exc:  # counted as an error; the first one is reported
            ok = False
            if not failures:
                failures.append(f"{type(exc).__name__}: {exc}")
        end = time.perf_counter()
        records.append((end, end - start, ok))


def run_closed_loop(
    make_client: Callable[[], Any],
    request: Callable[[Any], None],
    *,
    concurrency: int,
    items_per_request: int,
    timing: WindowTiming,
    metrics_url: str,
) -> LoadLevel:
    """``concurrency`` threads, each with its own client from ``make_client()`` (closed with
    ``.close()``), calling ``request(client)`` back to back; windows of completed requests until
    three agree. A window lasts ``timing.window_s`` or three warm-up median latencies, whichever
    is longer. Percentiles are of the requests completed in the last three windows."""
    records: list[tuple[float, float, bool]] = []
    failures: list[str] = []
    stop = threading.Event()
    clients = [make_client() for _ in range(concurrency)]
    threads = [threading.Thread(target=_client_loop, args=(c, request, stop, records, failures), daemon=True) for c in clients]
    bounds: list[float] = []
    cpu: list[float] = []
    snapshots: list[MetricsSnapshot] = []
    stretch = [0.0]
    with httpx.Client() as scraper:

        def mark() -> None:
            bounds.append(time.perf_counter())
            cpu.append(time.process_time())
            snapshots.append(scrape(metrics_url, scraper))

        def window(seconds: float) -> float:
            if not bounds:
                time.sleep(seconds)
                # Every client finishes a request before the first window, and a window holds a
                # few round trips even when one request takes longer than the window asked for.
                deadline = time.monotonic() + WARMUP_TIMEOUT_S
                while len(records) < concurrency and time.monotonic() < deadline:
                    time.sleep(0.01)
                stretch[0] = WINDOW_ROUND_TRIPS * float(np.median([latency for _, latency, _ in list(records)] or [0.0]))
                mark()
                return 0.0
            time.sleep(max(seconds, stretch[0]))
            mark()
            done = sum(1 for end, _, ok in list(records) if ok and bounds[-2] <= end < bounds[-1])
            return done / (bounds[-1] - bounds[-2])

        for thread in threads:
            thread.start()
        try:
            stability = windows_until_stable(window, timing)
        finally:
            stop.set()
            for thread in threads:
                thread.join()
            for c in clients:
                c.close()
    first = max(0, len(bounds) - 1 - STABLE_WINDOWS)
    start, end = bounds[first], bounds[-1]
    measured = [(latency, ok) for done, latency, ok in records if start <= done < end]
    ok_latencies = np.array([latency for latency, ok in measured if ok])
    errors = sum(1 for _, ok in measured if not ok)
    if len(ok_latencies) == 0:
        raise BenchError(f"no request succeeded at concurrency {concurrency}: {failures[0] if failures else 'none finished in time'}")
    p50, p90, p99 = (1e3 * float(np.percentile(ok_latencies, q)) for q in (50, 90, 99))
    return LoadLevel(
        concurrency=concurrency,
        items_per_request=items_per_request,
        stability=stability,
        requests=len(ok_latencies),
        errors=errors,
        latency_ms=(p50, p90, p99),
        client_cpu_ms_per_request=1e3 * (cpu[-1] - cpu[first]) / max(len(measured), 1),
        server=snapshots[-1].minus(snapshots[first]),
    )


REFERENCE_BATCH = 8


def flow_encoder_reference(model: Path) -> float:
    """Flows/s of the model's flow encoder in this process at batch 8 on one thread."""
    from dance.reward.runtime import OnnxEncoders

    encoders = OnnxEncoders(model, intra_op_threads=1)
    size = encoders.info.input_size
    batch = np.random.default_rng(0).normal(size=(REFERENCE_BATCH, 2, size, size)).astype(np.float32)

    def work() -> int:
        encoders.encode_flow(batch)
        return REFERENCE_BATCH

    return in_process_rate(work, WindowTiming()).rate


def reference_line(model: Path) -> str:
    """The report line with the machine's reference figure: machines of one kind differ by up to
    3x, and this figure says which one a report came from."""
    return f"Flow encoder in this process, batch {REFERENCE_BATCH}, one thread: {flow_encoder_reference(model):.0f} flows/s (the machine's reference figure).\n"
