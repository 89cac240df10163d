"""Closed-loop load on the reward service against its own limit (Triton perf_analyzer style).

    python -m bench.reward_load --out bench/results/reward_load.md
    python -m bench.reward_load --quick

A concurrency sweep (each client sends one request, waits for the answer, sends the next) with
the items per request a vectorised env would send, measured over fixed windows after a warm-up
until three agree within 10 %. Right after each level, the **limit**: the same ONNX sessions
(`dance.reward.runtime.OnnxEncoders`, same thread settings) and, for frame input, the same flow
backend, called in this process back to back at the batch size the service's batcher formed
(items / executions from /metrics), and the ratio service / limit. Variants at one concurrency:
batching off, protobuf vs JSON for 128x128 frame pairs, frames vs flow input, window vs track
reference.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.common import (
    BatcherSplit,
    LoadLevel,
    ServiceProcess,
    Stability,
    WindowTiming,
    add_timing_flags,
    batcher_split,
    bench_main,
    ensure_model,
    fmt,
    in_process_rate,
    machine_info,
    markdown_table,
    moving_frames,
    positive_ints,
    reference_line,
    report_header,
    run_closed_loop,
    server_ms_per_request,
    service_cpu_ms_per_request,
    timing_from_args,
    write_report,
    write_song,
)

PROG = "python -m bench.reward_load"
QUICK_TIMING = WindowTiming(window_s=0.25, warmup_s=0.2, max_windows=3)
# Flows of a 64 px frame moving a few pixels per frame: the size of the motion does not change the cost.
FLOW_SCALE = 2.0
# prepare_flow is a side figure of the report: short windows keep it from doubling the run time.
DIAGNOSTIC_TIMING = WindowTiming(window_s=0.15, warmup_s=0.05, max_windows=3)
# Issue 18's service/limit targets at 16 clients, by items per request: one item per request carries
# the whole per-request cost, so its bar is lower than a batch's.
RATIO_TARGETS = {1: 0.5, 8: 0.9}
PROTOBUF_TARGET = 2.0
# Issue 18: what a 1-item request may cost the service beyond the model runs themselves.
CPU_TARGET_MS = 1.0


@dataclass(frozen=True)
class RewardLoadConfig:
    """Everything that shapes a reward_load run; saved as <out>.json next to the report."""

    concurrency: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64)
    items: tuple[int, ...] = (1, 8)
    variant_concurrency: int = 16
    variant_items: int = 8
    batching_off_items: tuple[int, ...] = (1, 8)
    protocol_concurrency: tuple[int, ...] = (1, 16)
    torch_one_thread: bool = True
    frame_size: int = 64
    protocol_frame_size: int = 128
    max_batch: int = 32
    max_wait_ms: float = 0.0
    flow_preset: str = "medium"
    adaptive_limit: bool = False
    max_delay_ms: float = 600_000.0
    client_retries: bool = False
    ticket_grace_ms: float = 0.0
    timing: WindowTiming = field(default_factory=WindowTiming)
    variants: bool = True
    model_dir: str | None = None
    quick: bool = False


@dataclass(frozen=True)
class Case:
    """One measured level: which server (batching on/off), which wire format and inputs."""

    variant: str
    concurrency: int
    items: int
    batching: bool = True
    protocol: str = "protobuf"
    motion: str = "flow"
    music: str = "track"
    frame_size: int = 64
    torch_threads: int | None = None
    # "http": a request each; "websocket": a message each on one connection per client.
    transport: str = "http"

    @property
    def pipeline(self) -> tuple[str, str, int]:
        # A frame stream's step is a frame pair's work in the service: DIS, then the encoders.
        return "frames" if self.motion == "streams" else self.motion, self.music, self.frame_size

    @property
    def endpoint(self) -> str:
        if self.motion == "streams":
            return "/streams/ws"
        return "/reward/ws" if self.transport == "websocket" else "/reward"


def plan(config: RewardLoadConfig) -> list[Case]:
    """The sweep (batching on, protobuf, flow input, track reference), then the variants."""
    base = Case("sweep", 1, 1, frame_size=config.frame_size)
    cases = [replace(base, concurrency=c, items=n) for n in config.items for c in config.concurrency]
    if not config.variants:
        return cases
    c, n = config.variant_concurrency, config.variant_items
    cases += [replace(base, variant="batching off", concurrency=c, items=k, batching=False) for k in config.batching_off_items]
    cases += [replace(base, variant="batching off over a WebSocket", concurrency=c, items=k, batching=False, transport="websocket")
              for k in config.batching_off_items]
    cases += [replace(base, variant="flows over a WebSocket", concurrency=c, items=k, transport="websocket") for k in config.items]
    cases += [replace(base, variant="frame streams over a WebSocket", concurrency=c, items=k, motion="streams") for k in config.items]
    cases += [
        replace(base, variant="frames input", concurrency=c, items=n, motion="frames"),
        replace(base, variant="window reference", concurrency=c, items=n, music="window"),
    ]
    if config.torch_one_thread:
        cases += [replace(base, variant="torch 1 thread", concurrency=c, items=k, torch_threads=1) for k in config.items]
    for protocol in ("protobuf", "json"):
        for clients in config.protocol_concurrency:
            cases.append(replace(base, variant=f"{protocol} frames {config.protocol_frame_size}px", concurrency=clients, items=n,
                                 protocol=protocol, motion="frames", frame_size=config.protocol_frame_size))
    return cases


def server_env(case: Case) -> dict[str, str]:
    """OMP_NUM_THREADS caps torch's intra-op threads in the service (its prepare_flow); onnxruntime
    keeps its own thread pool."""
    return {} if case.torch_threads is None else {"OMP_NUM_THREADS": str(case.torch_threads)}


def server_settings(config: RewardLoadConfig, model_dir: Path, case: Case) -> dict[str, object]:
    """Batching off: one request per execution (max_batch = its items, no waiting). Admission never
    refuses here: this bench's clients do not retry, so a 503 would be an error in a figure of the
    model path, and shedding is `bench.overload`'s to measure (at the services' 100 ms default the
    batching-off variant at 16 clients was refused hundreds of times)."""
    common = {"model_dir": str(model_dir), "flow_backend": "dis", "flow_options": {"preset": config.flow_preset}, "max_delay_ms": config.max_delay_ms,
              "adaptive_limit": config.adaptive_limit, "ticket_grace_ms": config.ticket_grace_ms}
    if case.batching:
        return {**common, "max_batch": config.max_batch, "max_wait_ms": config.max_wait_ms}
    return {**common, "max_batch": case.items, "max_wait_ms": 0}


class Inputs:
    """Request inputs of every kind, made once per (kind, items, size)."""

    def __init__(self, window: int, seed: int = 0) -> None:
        self.window = window
        self.rng = np.random.default_rng(seed)

    def motion(self, kind: str, items: int, size: int) -> dict[str, np.ndarray]:
        if kind in ("frames", "streams"):
            frames_a, frames_b = moving_frames(items, size)
            return {"frames": np.stack([frames_a, frames_b], axis=1)}
        return {"flows": (FLOW_SCALE * self.rng.standard_normal((items, 2, size, size))).astype(np.float32)}

    def windows(self, items: int) -> np.ndarray:
        return self.rng.standard_normal((items, 2 * self.window + 1, 35)).astype(np.float32)


class InProcessLimit:
    """The models' own cost, called in this process with no HTTP, batcher or preprocessing: the
    flow backend (frames input), the flow encoder, and the music encoder (window input; a track
    reference is a row lookup), at one batch size, back to back."""

    def __init__(self, model_dir: Path, flow_preset: str, timing: WindowTiming) -> None:
        from dance.flow import get_backend
        from dance.reward.runtime import OnnxEncoders

        # The same encoders the service builds, with the service's default thread settings.
        self.encoders = OnnxEncoders(model_dir)
        self.flow = get_backend("dis", preset=flow_preset)
        self.timing = timing
        self.inputs = Inputs(self.encoders.info.window, seed=1)
        self.measured: list[tuple[tuple[str, str, int, int], Stability]] = []
        self.preprocessing: dict[tuple[int, int, int], Stability] = {}

    def rate(self, pipeline: tuple[str, str, int], batch: int) -> Stability:
        """Items/s of the models of ``pipeline`` at ``batch`` items per call, measured now (so
        that it sees the same machine load as the level just before it)."""
        motion, music, frame_size = pipeline
        given = self.inputs.motion(motion, batch, frame_size)
        windows = self.inputs.windows(batch) if music == "window" else None
        prepared = np.zeros((batch, 2, self.encoders.info.input_size, self.encoders.info.input_size), np.float32)

        def work() -> int:
            if motion == "frames":
                self.flow.estimate(given["frames"][:, 0], given["frames"][:, 1])
            self.encoders.encode_flow(prepared)
            if windows is not None:
                self.encoders.encode_music(windows)
            return batch

        stability = in_process_rate(work, self.timing)
        self.measured.append(((*pipeline, batch), stability))
        self._preprocessing(frame_size, batch)
        return stability

    def _preprocessing(self, frame_size: int, batch: int) -> None:
        """prepare_flow, the service's own work before the flow encoder, for the report: with
        torch's default intra-op threads (as the service runs it) and with one."""
        import torch

        from dance.reward.preprocess import prepare_flow

        flows = self.inputs.motion("flow", batch, frame_size)["flows"]
        size = self.encoders.info.input_size
        default = torch.get_num_threads()
        for threads in dict.fromkeys((default, 1)):
            key = (frame_size, batch, threads)
            if key not in self.preprocessing:
                torch.set_num_threads(threads)
                try:
                    self.preprocessing[key] = in_process_rate(lambda: len(prepare_flow(flows, size)), DIAGNOSTIC_TIMING)
                finally:
                    torch.set_num_threads(default)


class StreamLoad:
    """One simulator's frame streams over the service's WebSocket: each step sends the next frame of
    each of its streams, the two frames of a pair (``frames`` (N, 2, H, W, 3)) in turn."""

    def __init__(self, client, frames: np.ndarray) -> None:
        from flowdance_client import FrameStreams

        self.client = client
        self.frames = frames
        self.streams = FrameStreams(client, len(frames), transport="websocket")
        self.streams.start(range(len(frames)), frames[:, 0])
        self._next = 1

    def step(self, music: dict):
        result = self.streams.reward(self.frames[:, self._next], **music)
        self._next = 1 - self._next
        return result

    def close(self) -> None:
        self.streams.close()
        self.client.close()


class SocketLoad:
    """One simulator's /reward calls over its own WebSocket (`flowdance_client.RewardSocket`)."""

    def __init__(self, client) -> None:
        from flowdance_client import RewardSocket

        self.client = client
        self.socket = RewardSocket(client, transport="websocket")
        self.reward = self.socket.reward

    def close(self) -> None:
        self.socket.close()
        self.client.close()


@dataclass(frozen=True)
class Measured:
    case: Case
    level: LoadLevel
    flow_encoder: BatcherSplit
    music_encoder: BatcherSplit
    flow: BatcherSplit
    formed_batch: int
    limit: Stability

    @property
    def ratio(self) -> float:
        return self.level.items_per_s / self.limit.rate

    @property
    def music_ms_per_request(self) -> float:
        return 1e3 * self.music_encoder.compute_s / max(self.level.requests, 1)

    @property
    def flow_ms_per_request(self) -> float:
        return 1e3 * self.flow.compute_s / max(self.level.requests, 1)


def measure_case(case: Case, url: str, track: tuple[str, int], inputs: Inputs, limit: InProcessLimit, config: RewardLoadConfig) -> Measured:
    from flowdance_client import RewardClient

    track_id, frames = track
    payload = inputs.motion(case.motion, case.items, case.frame_size)
    if case.music == "window":
        payload["windows"] = inputs.windows(case.items)
    else:
        payload["track_ids"] = [track_id] * case.items
        payload["track_frames"] = inputs.rng.integers(0, frames, case.items)

    def make_client() -> RewardClient:
        # No retries by default: a 503 must show up as an error, not as a slow request.
        return RewardClient(url, protocol=case.protocol, retries=None if config.client_retries else 0, timeout=120.0)

    if case.motion == "streams":
        music = {name: payload[name] for name in ("windows", "track_ids", "track_frames") if name in payload}
        connect, request = (lambda: StreamLoad(make_client(), payload["frames"])), (lambda load: load.step(music))
    elif case.transport == "websocket":
        connect, request = (lambda: SocketLoad(make_client())), (lambda load: load.reward(**payload))
    else:
        connect, request = make_client, (lambda client: client.reward(**payload))
    level = run_closed_loop(
        connect,
        request,
        concurrency=case.concurrency,
        items_per_request=case.items,
        timing=config.timing,
        metrics_url=url,
    )
    encoder = batcher_split(level.server, "flow_encoder")
    formed = int(np.clip(round(encoder.items_per_execution), 1, config.max_batch)) if encoder.executions else case.items
    return Measured(
        case=case,
        level=level,
        flow_encoder=encoder,
        music_encoder=batcher_split(level.server, "music_encoder"),
        flow=batcher_split(level.server, "flow"),
        formed_batch=formed,
        limit=limit.rate(case.pipeline, formed),
    )


LEVEL_HEADERS = (
    "variant", "wire", "motion", "music", "clients", "items/req", "req/s", "items/s", "p50 ms", "p90 ms", "p99 ms",
    "errors", "windows", "formed batch", "limit items/s", "service/limit", "server ms/req", "queue ms/job",
    "encoder ms/exec", "music enc ms/req", "flow ms/req", "service CPU ms/req", "of it outside models", "client CPU ms/req",
)


def level_row(m: Measured) -> list[str]:
    lvl, c = m.level, m.case
    motion = f"{c.motion} {c.frame_size}px"
    return [
        c.variant, c.protocol, motion, c.music, str(c.concurrency), str(c.items), fmt(lvl.requests_per_s), fmt(lvl.items_per_s),
        *(fmt(x) for x in lvl.latency_ms), str(lvl.errors), lvl.stability.describe(), fmt(m.flow_encoder.items_per_execution),
        fmt(m.limit.rate), fmt(m.ratio, 2), fmt(server_ms_per_request(lvl.server, c.endpoint)), fmt(m.flow_encoder.queue_ms_per_job),
        fmt(m.flow_encoder.compute_ms_per_execution), fmt(m.music_ms_per_request, 2), fmt(m.flow_ms_per_request, 2),
        *(fmt(x, 2) for x in service_cpu_ms_per_request(lvl.server, c.endpoint)), fmt(lvl.client_cpu_ms_per_request, 2),
    ]


def _find(results: Sequence[Measured], **where: object) -> Measured | None:
    for m in results:
        if all(getattr(m.case, key) == value for key, value in where.items()):
            return m
    return None


def _verdict(met: bool) -> str:
    return "**met**" if met else "**missed**"


def targets(results: Sequence[Measured], config: RewardLoadConfig) -> list[str]:
    """Issue 18's targets (and issue 9's protobuf and track ones), each with the figures it was judged on."""
    c, n = config.variant_concurrency, config.variant_items
    lines = []
    for variant, over in (("sweep", "POST /reward"), ("flows over a WebSocket", "/reward/ws")):
        for items in config.items:
            m = _find(results, variant=variant, concurrency=c, items=items)
            if m:
                target = RATIO_TARGETS.get(items)
                judged = f"(target >= {target:g}) {_verdict(m.ratio >= target)}" if target is not None else "(no target at this size)"
                lines.append(
                    f"- {c} clients x {items} item(s) over {over}: service {fmt(m.level.items_per_s)} items/s vs limit {fmt(m.limit.rate)} at the "
                    f"formed batch {m.formed_batch}: ratio {fmt(m.ratio, 2)} {judged}"
                )
        m = _find(results, variant=variant, concurrency=c, items=1)
        if m:
            cpu, outside = service_cpu_ms_per_request(m.level.server, m.case.endpoint)
            lines.append(
                f"- {c} clients x 1 item over {over}: service CPU {fmt(cpu, 2)} ms per request, {fmt(outside, 2)} ms of it outside the models "
                f"(target <= {CPU_TARGET_MS:g} ms outside the models) {_verdict(outside <= CPU_TARGET_MS)}; the client's "
                f"{fmt(m.level.client_cpu_ms_per_request, 2)} ms"
            )
    for on_variant, off_variant, over in (("sweep", "batching off", "POST /reward"),
                                          ("flows over a WebSocket", "batching off over a WebSocket", "/reward/ws")):
        on, off = _find(results, variant=on_variant, concurrency=c, items=1), _find(results, variant=off_variant, concurrency=c, items=1)
        if on and off:
            p99_on, p99_off = on.level.latency_ms[2], off.level.latency_ms[2]
            lines.append(
                f"- {c} clients x 1 item over {over}, batching on vs off: p99 {fmt(p99_on)} ms vs {fmt(p99_off)} ms (target: on <= off) "
                f"{_verdict(p99_on <= p99_off)}; throughput {fmt(on.level.items_per_s)} vs {fmt(off.level.items_per_s)} items/s"
            )
    size = config.protocol_frame_size
    for clients in config.protocol_concurrency:
        pb = _find(results, variant=f"protobuf frames {size}px", concurrency=clients)
        js = _find(results, variant=f"json frames {size}px", concurrency=clients)
        if pb and js:
            speedup = pb.level.requests_per_s / js.level.requests_per_s
            latency = js.level.latency_ms[0] / pb.level.latency_ms[0]
            lines.append(
                f"- protobuf vs JSON, {n} frame pairs {size}x{size}, {clients} client(s): {fmt(pb.level.requests_per_s)} vs "
                f"{fmt(js.level.requests_per_s)} req/s = {fmt(speedup, 2)}x, p50 {fmt(pb.level.latency_ms[0])} vs "
                f"{fmt(js.level.latency_ms[0])} ms = {fmt(latency, 2)}x (target >= {PROTOBUF_TARGET:g}x) {_verdict(min(speedup, latency) >= PROTOBUF_TARGET)}"
            )
    track, window = _find(results, variant="sweep", concurrency=c, items=n), _find(results, variant="window reference")
    if track and window:
        lines.append(
            f"- track vs window reference, {c} clients x {n} items: music encoder {fmt(track.music_ms_per_request, 2)} vs "
            f"{fmt(window.music_ms_per_request, 2)} ms of compute per request, {fmt(track.level.items_per_s)} vs "
            f"{fmt(window.level.items_per_s)} items/s {_verdict(track.music_encoder.items == 0 and window.music_encoder.items > 0)}"
        )
    return lines


def limit_table(limit: InProcessLimit) -> str:
    """Median over the levels of each (pipeline, batch) limit."""
    groups: dict[tuple[str, str, int, int], list[float]] = {}
    for key, stability in limit.measured:
        groups.setdefault(key, []).append(stability.rate)
    rows = []
    for (motion, music, size, batch), rates in sorted(groups.items()):
        models = ("DIS + " if motion == "frames" else "") + "flow encoder" + (" + music encoder" if music == "window" else "")
        rate = float(np.median(rates))
        rows.append([f"{models} ({motion} {size}px)", str(batch), fmt(rate), fmt(1e3 * batch / rate, 2), str(len(rates))])
    return markdown_table(["models", "batch", "items/s (median)", "ms/batch", "measurements"], rows)


def preprocessing_table(limit: InProcessLimit) -> str:
    """prepare_flow's time per call with torch's default intra-op threads and with one."""
    threads = sorted({t for _, _, t in limit.preprocessing}, reverse=True)
    rows = []
    for size, batch in sorted({(s, b) for s, b, _ in limit.preprocessing}):
        cells = [limit.preprocessing.get((size, batch, t)) for t in threads]
        rows.append([f"{size}px", str(batch), *(fmt(1e3 * batch / c.rate, 2) if c else "-" for c in cells)])
    return markdown_table(["flow size", "batch", *(f"ms/call, torch {t} thread(s)" for t in threads)], rows)


def run(config: RewardLoadConfig, out: Path | None, command: str) -> list[Measured]:
    from flowdance_client import RewardClient

    machine = machine_info()
    cases = plan(config)
    results: list[Measured] = []
    with tempfile.TemporaryDirectory(prefix="flowdance-bench-") as tmp:
        workdir = Path(tmp)
        model_dir = ensure_model(Path(config.model_dir) if config.model_dir else None, workdir)
        reference = reference_line(model_dir)
        song = write_song(workdir)
        limit = InProcessLimit(model_dir, config.flow_preset, config.timing)
        inputs = Inputs(limit.encoders.info.window)
        servers: dict[str, list[Case]] = {}
        for case in cases:
            key = json.dumps([server_settings(config, model_dir, case), server_env(case)], sort_keys=True)
            servers.setdefault(key, []).append(case)
        with tqdm(total=len(cases), desc="reward load", unit="level", file=sys.stderr) as bar:
            for index, (key, group) in enumerate(servers.items()):
                settings, env = json.loads(key)
                with ServiceProcess("services.reward", settings, workdir / f"reward-{index}.log", env=env) as url:
                    with RewardClient(url) as client:
                        info = client.register_track(song)
                    for case in group:
                        bar.set_postfix_str(f"{case.variant} c={case.concurrency} n={case.items}")
                        results.append(measure_case(case, url, (info.track_id, info.frames), inputs, limit, config))
                        bar.update()
    # Measured server by server; reported in the order of the plan.
    results.sort(key=lambda m: cases.index(m.case))
    sweep = [m for m in results if m.case.variant == "sweep"]
    variants = [m for m in results if m.case.variant != "sweep"]
    parts = [
        report_header("Reward service under closed-loop load vs its in-process limit", command, config, machine),
        reference,
        "Load generator: one thread per client, each with its own keep-alive httpx client (flowdance_client.clients, "
        + ("retrying a 503 as told" if config.client_retries else "no retries") + "), in this process; the service runs as its own process (`python -m services.reward`). "
        "`client CPU ms/req` is this process's CPU time per request: the generator shares the cores with the service. "
        "`limit`: the models alone (the same ONNX sessions; for frame input also the same DIS flow backend) called here back "
        "to back at the batch size the batcher formed (flow_encoder items / executions from /metrics, rounded), measured "
        "right after the level; `service/limit` = service items/s / limit items/s. The service's own preprocessing "
        "(prepare_flow), decoding and HTTP are what the ratio charges to the service. "
        "Split from /metrics deltas over the measured windows: `server ms/req` (the service's request clock), "
        "`queue ms/job` (flow encoder batcher wait), `encoder ms/exec` (one flow encoder execution), "
        "`music enc ms/req` and `flow ms/req` (music encoder and flow backend compute per request).\n",
        "### Concurrency sweep (batching on, protobuf, flow input, track reference)\n",
        markdown_table(LEVEL_HEADERS, [level_row(m) for m in sweep]),
    ]
    if variants:
        parts += [f"### Variants at {config.variant_concurrency} clients\n", markdown_table(LEVEL_HEADERS, [level_row(m) for m in variants])]
    parts += [
        "### In-process limit by batch size\n",
        limit_table(limit),
        "### prepare_flow, the service's preprocessing before the flow encoder (not in the limit)\n",
        preprocessing_table(limit),
        "### Targets (issue 18; protobuf and track: issue 9)\n",
        "\n".join(targets(results, config)) + "\n",
    ]
    write_report("\n".join(parts), out, config, machine, command)
    return results


def parse_args(argv: Sequence[str] | None) -> tuple[RewardLoadConfig, Path | None]:
    defaults = RewardLoadConfig()
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0] + ". Starts its own reward service(s) on loopback; "
                                     "the model is an untrained exported `small` model in a temp dir unless --model-dir is given.")
    parser.add_argument("--concurrency", type=positive_ints, default=defaults.concurrency, help="comma-separated client counts of the sweep (default %(default)s)")
    parser.add_argument("--items", type=positive_ints, default=defaults.items, help="comma-separated items per request (default %(default)s)")
    parser.add_argument("--variant-concurrency", type=int, default=defaults.variant_concurrency, help="clients for the variants and the targets (default %(default)s)")
    parser.add_argument("--variant-items", type=int, default=defaults.variant_items, help="items per request of the frames/window/protocol variants (default %(default)s)")
    parser.add_argument("--batching-off-items", type=positive_ints, default=defaults.batching_off_items, help="items per request of the batching-off variant, one server each (default %(default)s)")
    parser.add_argument("--protocol-concurrency", type=positive_ints, default=defaults.protocol_concurrency, help="client counts of the protobuf vs JSON variant (default %(default)s)")
    parser.add_argument("--no-torch-variant", dest="torch_one_thread", action="store_false", help="skip the variant whose service runs torch (prepare_flow) on 1 thread")
    parser.add_argument("--no-variants", dest="variants", action="store_false", help="only the sweep")
    parser.add_argument("--frame-size", type=int, default=defaults.frame_size, help="side of the flows/frames of the sweep, px (default %(default)s, the envs' frame size)")
    parser.add_argument("--protocol-frame-size", type=int, default=defaults.protocol_frame_size, help="side of the frame pairs of the protobuf vs JSON variant (default %(default)s)")
    parser.add_argument("--max-batch", type=int, default=defaults.max_batch, help="service max_batch with batching on (default %(default)s)")
    parser.add_argument("--max-wait-ms", type=float, default=defaults.max_wait_ms, help="service max_wait_ms with batching on (default %(default)s)")
    parser.add_argument("--flow-preset", choices=("ultrafast", "fast", "medium"), default=defaults.flow_preset, help="DIS preset of the frames input, service and limit (default %(default)s)")
    add_timing_flags(parser, defaults.timing)
    parser.add_argument("--adaptive-limit", choices=("true", "false"), default="false", help="the service's adaptive_limit, the row limit learnt from its throughput (default %(default)s)")
    parser.add_argument("--max-delay-ms", type=float, default=defaults.max_delay_ms, help="the service's admission delay bound (default %(default)s: never refuse, as the sweep measures throughput; the service's own default is 100)")
    parser.add_argument("--client-retries", action="store_true", help="clients retry a 503 when told (Retry-After-Ms), as flowdance_client does by default: latencies then include the retries, and errors count only what failed for good")
    parser.add_argument("--ticket-grace-ms", type=float, default=defaults.ticket_grace_ms, help="the service's ticket_grace_ms: how long past its due time a refused client's ticket holds its rows (default %(default)s, the service's own: no tickets, the refused clients get in in no order; 100 turns them on)")
    parser.add_argument("--model-dir", type=Path, help="exported model folder (default: export an untrained small model to a temp dir)")
    parser.add_argument("--quick", action="store_true", help="CI mode, about a minute: 1 and 16 clients, variants at 4 items, batching off for 1 item, protocols at 1 client, 0.25 s windows, at most 3 (overrides those flags)")
    parser.add_argument("--out", type=Path, help="also write the markdown report here (and the config as <out>.json)")
    args = parser.parse_args(argv)
    for name in ("frame_size", "protocol_frame_size", "max_batch", "variant_concurrency", "variant_items"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if not args.ticket_grace_ms >= 0:
        parser.error("--ticket-grace-ms must be >= 0 (0: no tickets)")
    timing = timing_from_args(parser, args)
    config = RewardLoadConfig(
        concurrency=args.concurrency, items=args.items, variant_concurrency=args.variant_concurrency, variant_items=args.variant_items,
        batching_off_items=args.batching_off_items, protocol_concurrency=args.protocol_concurrency,
        torch_one_thread=args.torch_one_thread,
        frame_size=args.frame_size, protocol_frame_size=args.protocol_frame_size, max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms, flow_preset=args.flow_preset, adaptive_limit=args.adaptive_limit == "true", max_delay_ms=args.max_delay_ms, client_retries=args.client_retries, ticket_grace_ms=args.ticket_grace_ms, timing=timing, variants=args.variants,
        model_dir=str(args.model_dir) if args.model_dir else None, quick=args.quick,
    )
    if args.quick:
        config = replace(config, concurrency=(1, 16), variant_concurrency=16, variant_items=4, batching_off_items=(1,),
                         protocol_concurrency=(1,), torch_one_thread=False, timing=QUICK_TIMING)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
