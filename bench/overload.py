"""Overload is shed at the door: 4x the clients the reward service can serve, for 60 s.

    python -m bench.overload --out bench/results/overload.md
    python -m bench.overload --quick

First `--capacity` clients (closed loop: send, wait, send again; no retries) for `--capacity-s`:
the unloaded p99 at capacity. Then 4x as many for `--overload-s`. Each client sends the same
request a trainer with `--items` envs sends (frame pairs of `--frame-size` px, track references),
so the flow backend and both encoders do their real work. A client answered 503 waits what the
answer's `Retry-After-Ms` (else `Retry-After`) asks and, as `flowdance_client` does (the clients
users run), asks for a retry ticket and sends it back after exactly that wait (without a ticket the
wait is spread as `flowdance_client` spreads it); or, with `--backoff-ms`, a fixed pause: clients
that come back sooner than they were told. A probe on its own connection GETs
/healthz every 100 ms throughout. The clients are coroutines on one event loop speaking raw
HTTP/1.1, so the generator costs the shared cores little. Reports: how fast 503s arrive, the admitted requests' p99 against the unloaded
p99, throughput, and /healthz's latency; and where the time went, from the service's /metrics over
each phase: the flow encoder's busy share of the phase, the batch it formed, the service's CPU per
answer (503s included), and the row limit learnt by the phase's end.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench.common import (
    ServiceProcess,
    batcher_split,
    bench_main,
    ensure_model,
    machine_info,
    markdown_table,
    moving_frames,
    reference_line,
    report_header,
    scrape,
    write_report,
    write_song,
)
from flowdance_client import RewardClient, codec
from flowdance_client.clients import TICKET_ASK, TICKET_HEADER, retry_after_seconds, spread_retry_after
from flowdance_client.proto import reward_pb2

PROG = "python -m bench.overload"
HEALTH_EVERY_S = 0.1


@dataclass(frozen=True)
class OverloadConfig:
    capacity: int = 16
    factor: int = 4
    capacity_s: float = 20.0
    overload_s: float = 60.0
    items: int = 4
    frame_size: int = 64
    backoff_ms: float | None = None
    max_delay_ms: float | None = None
    adaptive_limit: bool | None = None
    model_dir: str | None = None
    ticket_grace_ms: float | None = None


def _body(track_id: str, frames: int, config: OverloadConfig) -> bytes:
    a, b = moving_frames(config.items, config.frame_size)
    request = {"frames_a": a, "frames_b": b, "track_ids": [track_id] * config.items, "track_frames": np.arange(config.items, dtype=np.int64) % frames}
    return codec.encode(request, reward_pb2.RewardRequest, codec.PROTOBUF)


async def _post(stream: tuple[asyncio.StreamReader, asyncio.StreamWriter], head: bytes, body: bytes) -> tuple[int, float | None, bytes | None]:
    """One keep-alive HTTP/1.1 POST: the status, the pause its headers ask for, read as
    `flowdance_client` reads them, and its Retry-Ticket if any (the body is read and dropped)."""
    reader, writer = stream
    writer.write(head + body)
    status_line = await reader.readline()
    if not status_line:
        raise ConnectionError("the service closed the connection")
    headers = {}
    while (line := await reader.readline()) not in (b"\r\n", b""):
        name, _, value = line.partition(b":")
        headers[name.strip().lower().decode("latin-1")] = value.strip().decode("latin-1")
    await reader.readexactly(int(headers.get("content-length", 0)))
    ticket = headers.get(TICKET_HEADER.lower())
    return int(status_line.split()[1]), retry_after_seconds(headers), ticket.encode("latin-1") if ticket else None


async def _client(
    port: int, head: bytes, body: bytes, until: float, backoff_s: float | None, records: list[tuple[int, float]], answers: list[float],
) -> None:
    """``head``: the request line and headers, without the blank line that ends them (the client adds
    its Retry-Ticket). ``records`` gets each try's status and seconds, ``answers`` each answer's
    seconds since its request's first try."""
    stream = await asyncio.open_connection("127.0.0.1", port)
    ticket, first_try = TICKET_ASK.encode(), time.perf_counter()
    try:
        while time.perf_counter() < until:
            start = time.perf_counter()
            retry_after = None
            try:
                status, retry_after, given = await _post(stream, head + b"Retry-Ticket: " + ticket + b"\r\n\r\n", body)
            except (ConnectionError, asyncio.IncompleteReadError):
                status, given = -1, None
                stream[1].close()
                stream = await asyncio.open_connection("127.0.0.1", port)
            end = time.perf_counter()
            records.append((status, end - start))
            if status == 200:
                answers.append(end - first_try)
                ticket, first_try = TICKET_ASK.encode(), end
            elif status == 503:
                ticket = given or ticket
                if backoff_s is not None:
                    pause = backoff_s
                else:
                    pause = retry_after if given and retry_after is not None else spread_retry_after(retry_after or 1.0)
                await asyncio.sleep(pause)
    finally:
        stream[1].close()


async def _probe_health(port: int, until: float, out: list[float]) -> None:
    stream = await asyncio.open_connection("127.0.0.1", port)
    head = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
    try:
        while time.perf_counter() < until:
            start = time.perf_counter()
            await _post(stream, head, b"")
            out.append(time.perf_counter() - start)
            await asyncio.sleep(HEALTH_EVERY_S)
    finally:
        stream[1].close()


def _load(url: str, body: bytes, clients: int, seconds: float, backoff_s: float | None) -> tuple[list[tuple[int, float]], list[float], list[float]]:
    """(status, seconds) of every request ``clients`` closed-loop clients sent in ``seconds``, the
    seconds of each answer since its request's first try, and those of each /healthz probe meanwhile.

    One thread and raw keep-alive HTTP/1.1 on an event loop, like wrk: a client thread per
    connection (httpx) spent the shared cores on the GIL, and a thread answered waited for it, so
    the figures measured the load generator as much as the service."""
    port = int(url.rsplit(":", 1)[1])
    head = f"POST /reward HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {codec.PROTOBUF}\r\nContent-Length: {len(body)}\r\n".encode()
    records: list[tuple[int, float]] = []
    answers: list[float] = []
    probe: list[float] = []

    async def main() -> None:
        until = time.perf_counter() + seconds
        await asyncio.gather(_probe_health(port, until, probe), *(_client(port, head, body, until, backoff_s, records, answers) for _ in range(clients)))

    asyncio.run(main())
    return records, answers, probe


def _ms(values: Sequence[float], q: float) -> str:
    return f"{1e3 * float(np.percentile(values, q)):.1f}" if len(values) else "-"


def run(config: OverloadConfig, out: Path | None, command: str) -> None:
    machine = machine_info()
    with tempfile.TemporaryDirectory(prefix="flowdance-overload-") as work:
        folder = Path(work)
        model = ensure_model(Path(config.model_dir) if config.model_dir else None, folder)
        reference = reference_line(model)
        settings = {"model_dir": str(model), "ort_intra_op_threads": 1}
        if config.max_delay_ms is not None:
            settings["max_delay_ms"] = config.max_delay_ms
        if config.adaptive_limit is not None:
            settings["adaptive_limit"] = config.adaptive_limit
        if config.ticket_grace_ms is not None:
            settings["ticket_grace_ms"] = config.ticket_grace_ms
        with ServiceProcess("services.reward", settings, folder / "reward.log", env={"OMP_NUM_THREADS": "1", "FLOWDANCE_CACHE_DIR": str(folder / "cache")}) as url:
            with RewardClient(url) as client:
                track = client.register_track(write_song(folder))
            body = _body(track.track_id, track.frames, config)
            backoff_s = None if config.backoff_ms is None else config.backoff_ms / 1000
            _load(url, body, config.capacity, 3.0, backoff_s)  # warm-up
            rows = []
            health: dict[str, list[float]] = {}
            results = {}
            for label, clients, seconds in (("capacity", config.capacity, config.capacity_s), (f"{config.factor}x overload", config.capacity * config.factor, config.overload_s)):
                before = scrape(url)
                records, answers, probe = _load(url, body, clients, seconds, backoff_s)
                after = scrape(url)
                delta = after.minus(before)
                encoder = batcher_split(delta, "flow_encoder")
                ok = [s for status, s in records if status == 200]
                shed = [s for status, s in records if status == 503]
                other = sum(1 for status, _ in records if status not in (200, 503))
                results[label] = ok
                health[label] = probe
                rows.append((label, clients, f"{seconds:g}", len(ok), f"{len(ok) / seconds:.1f}", _ms(ok, 50), _ms(ok, 99), len(shed), _ms(shed, 50), _ms(shed, 99), f"{1e3 * max(shed):.1f}" if shed else "-", other,
                             _ms(answers, 50), _ms(answers, 99), f"{1e3 * max(answers):.1f}" if answers else "-", _ms(probe, 99), f"{1e3 * max(probe):.1f}",
                             f"{100 * encoder.compute_s / seconds:.0f}", f"{encoder.items_per_execution:.1f}",
                             f"{1e3 * delta.value('process_cpu_seconds_total') / len(ok):.2f}" if ok else "-",
                             f"{after.value('flowdance_admission_row_limit', model='reward'):.0f}"))
    capacity_p99 = float(np.percentile(results["capacity"], 99))
    overload_p99 = float(np.percentile(results[f"{config.factor}x overload"], 99))
    table = markdown_table(
        ["phase", "clients", "s", "200s", "200/s", "200 p50 ms", "200 p99 ms", "503s", "503 p50 ms", "503 p99 ms", "503 max ms", "other",
         "answer p50 ms", "answer p99 ms", "answer max ms", "/healthz p99 ms", "/healthz max ms",
         "encoder busy %", "formed batch", "service CPU ms/200", "row limit at end"], rows
    )
    verdict = markdown_table(
        ["target", "measured", "verdict"],
        [
            ("503s arrive in <= 50 ms (p99)", f"{rows[1][9]} ms", "met" if rows[1][9] != "-" and float(rows[1][9]) <= 50 else "missed"),
            ("admitted p99 <= 2x unloaded p99 at capacity", f"{1e3 * overload_p99:.0f} vs {1e3 * capacity_p99:.0f} ms = {overload_p99 / capacity_p99:.2f}x", "met" if overload_p99 <= 2 * capacity_p99 else "missed"),
            ("/healthz within 100 ms", f"max {max(max(v) for v in health.values()) * 1e3:.1f} ms", "met" if max(max(v) for v in health.values()) <= 0.1 else "missed"),
        ],
    )
    write_report("\n".join([report_header("Overload shed at the door", command, config, machine), reference, "### Phases\n", table, "### Targets (issue 20)\n", verdict]), out, config, machine, command)


def parse_args(argv: Sequence[str] | None) -> tuple[OverloadConfig, Path | None]:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    defaults = OverloadConfig()
    parser.add_argument("--capacity", type=int, default=defaults.capacity, help="clients the service serves without queueing up (default %(default)s)")
    parser.add_argument("--factor", type=int, default=defaults.factor, help="overload: this many times the capacity's clients (default %(default)s)")
    parser.add_argument("--capacity-s", type=float, default=defaults.capacity_s, help="seconds at capacity (default %(default)s)")
    parser.add_argument("--overload-s", type=float, default=defaults.overload_s, help="seconds of overload (default %(default)s)")
    parser.add_argument("--items", type=int, default=defaults.items, help="frame pairs per request (default %(default)s)")
    parser.add_argument("--frame-size", type=int, default=defaults.frame_size, help="frame side in px (default %(default)s)")
    parser.add_argument("--backoff-ms", type=float, default=defaults.backoff_ms, help="a fixed pause after a 503 instead of the pause the answer asks for (default: Retry-After-Ms, else Retry-After, spread as flowdance_client does)")
    parser.add_argument("--max-delay-ms", type=float, default=defaults.max_delay_ms, help="the service's admission bound (default: the service's own default)")
    parser.add_argument("--adaptive-limit", choices=("true", "false"), help="the service's adaptive_limit: also refuse rows beyond the limit learnt from its throughput (default: the service's own default)")
    parser.add_argument("--ticket-grace-ms", type=float, help="the service's ticket_grace_ms (default: the service's own, 0: no tickets, the refused clients get in in no order; 100 turns them on)")
    parser.add_argument("--model-dir", help="exported model (default: an untrained small export in a temp dir)")
    parser.add_argument("--quick", action="store_true", help="4 clients at capacity for 3 s, 4x for 5 s")
    parser.add_argument("--out", type=Path, help="also write the report here (and its config as .json)")
    args = parser.parse_args(argv)
    adaptive_limit = None if args.adaptive_limit is None else args.adaptive_limit == "true"
    if args.ticket_grace_ms is not None and not args.ticket_grace_ms >= 0:
        parser.error("--ticket-grace-ms must be >= 0 (0: no tickets)")
    config = OverloadConfig(
        args.capacity, args.factor, args.capacity_s, args.overload_s, args.items, args.frame_size, args.backoff_ms, args.max_delay_ms, adaptive_limit, args.model_dir, args.ticket_grace_ms,
    )
    if args.quick:
        config = replace(config, capacity=4, capacity_s=3.0, overload_s=5.0)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
