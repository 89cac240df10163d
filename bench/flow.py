"""Optical-flow pairs per second of each backend at the envs' frame sizes, in-process and through
the flow service.

    python -m bench.flow --out bench/results/flow.md
    python -m bench.flow --raft-small        # adds raft_small with RANDOM weights: a speed figure only

In-process: the backend's ``estimate`` on a batch of textured frame pairs, back to back. Service:
``python -m services.flow`` with the same backend on loopback, under closed-loop load from
``--concurrency`` keep-alive clients each sending a batch of pairs (protobuf).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from tqdm import tqdm

from bench.common import (
    BenchError,
    BenchUsageError,
    ServiceProcess,
    WindowTiming,
    add_timing_flags,
    batcher_split,
    bench_main,
    fmt,
    in_process_rate,
    machine_info,
    markdown_table,
    moving_frames,
    positive_ints,
    report_header,
    run_closed_loop,
    server_ms_per_request,
    timing_from_args,
    write_report,
)

PROG = "python -m bench.flow"
DIS_PRESETS = ("ultrafast", "fast", "medium")
QUICK_TIMING = WindowTiming(window_s=0.3, warmup_s=0.2, max_windows=4)
# torchvision RAFT needs sides >= 128 and divisible by 8 (docs/internals.md, pitfalls).
RAFT_MIN_SIDE = 128
RAFT_SIDE_MULTIPLE = 8


@dataclass(frozen=True)
class FlowBenchConfig:
    """Everything that shapes a flow benchmark run; saved as <out>.json next to the report."""

    presets: tuple[str, ...] = DIS_PRESETS
    sizes: tuple[int, ...] = (64, 96, 128)
    pairs_per_request: int = 8
    concurrency: int = 4
    raft_small: bool = False
    timing: WindowTiming = field(default_factory=WindowTiming)
    quick: bool = False


@dataclass(frozen=True)
class Backend:
    label: str
    name: str
    options: dict
    sizes: tuple[int, ...]


def backends(config: FlowBenchConfig) -> list[Backend]:
    chosen = [Backend(f"dis {preset}", "dis", {"preset": preset}, config.sizes) for preset in config.presets]
    if config.raft_small:
        sizes = tuple(s for s in config.sizes if s >= RAFT_MIN_SIDE and s % RAFT_SIDE_MULTIPLE == 0)
        if not sizes:
            raise BenchUsageError(f"--raft-small needs a size >= {RAFT_MIN_SIDE} divisible by {RAFT_SIDE_MULTIPLE} in --sizes, got {config.sizes}")
        chosen.append(Backend("raft_small, RANDOM weights (speed only, its flow is noise)", "raft", {"model": "raft_small", "allow_random_weights": True}, sizes))
    return chosen


HEADERS = ("backend", "size", "in-process pairs/s", "in-process ms/pair", "service pairs/s", "service/in-process", "p50 ms/req",
           "p99 ms/req", "server ms/req", "flow compute ms/pair", "client CPU ms/req", "windows (in-process / service)")


def run(config: FlowBenchConfig, out: Path | None, command: str) -> None:
    from dance.flow import FlowError, get_backend
    from flowdance_client import FlowClient

    machine = machine_info()
    rows = []
    chosen = backends(config)
    n = config.pairs_per_request
    with tempfile.TemporaryDirectory(prefix="flowdance-bench-") as tmp, tqdm(total=sum(len(b.sizes) for b in chosen), desc="flow", unit="row", file=sys.stderr) as bar:
        for index, backend in enumerate(chosen):
            try:
                local = get_backend(backend.name, **backend.options)
            except FlowError as exc:
                raise BenchError(f"{backend.label}: {exc}") from None
            settings = {"flow_backend": backend.name, "flow_options": backend.options}
            with ServiceProcess("services.flow", settings, Path(tmp) / f"flow-{index}.log") as url:
                for size in backend.sizes:
                    bar.set_postfix_str(f"{backend.label} {size}px")
                    frames_a, frames_b = moving_frames(n, size, seed=size)
                    alone = in_process_rate(lambda: len(local.estimate(frames_a, frames_b)), config.timing)
                    level = run_closed_loop(
                        lambda: FlowClient(url, retries=0, timeout=120.0),
                        lambda client: client.flow(frames_a, frames_b),
                        concurrency=config.concurrency,
                        items_per_request=n,
                        timing=config.timing,
                        metrics_url=url,
                    )
                    split = batcher_split(level.server, "flow")
                    rows.append([
                        backend.label, f"{size}x{size}", fmt(alone.rate), fmt(1e3 / alone.rate, 2), fmt(level.items_per_s),
                        fmt(level.items_per_s / alone.rate, 2), fmt(level.latency_ms[0]), fmt(level.latency_ms[2]),
                        fmt(server_ms_per_request(level.server, "/flow")), fmt(1e3 * split.compute_s / split.items if split.items else None, 2),
                        fmt(level.client_cpu_ms_per_request, 2), f"{alone.describe()} / {level.stability.describe()}",
                    ])
                    bar.update()
    text = "\n".join([
        report_header("Optical flow: pairs per second in-process and through the flow service", command, config, machine),
        f"Frames: textured RGB pairs (blurred noise, shifted 2 px right and 1 px down). Service: {config.concurrency} clients, "
        f"{n} pairs per request, protobuf, keep-alive httpx clients on threads of this process; the service runs as its own "
        "process. `flow compute ms/pair`: the service's backend time per pair from /metrics.\n",
        markdown_table(HEADERS, rows),
    ])
    write_report(text, out, config, machine, command)


def parse_args(argv: Sequence[str] | None) -> tuple[FlowBenchConfig, Path | None]:
    defaults = FlowBenchConfig()
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", type=lambda text: tuple(p for p in text.split(",") if p), default=defaults.presets,
                        help=f"comma-separated DIS presets from {', '.join(DIS_PRESETS)} (default %(default)s)")
    parser.add_argument("--sizes", type=positive_ints, default=defaults.sizes, help="comma-separated square frame sides, px (default %(default)s)")
    parser.add_argument("--pairs-per-request", type=int, default=defaults.pairs_per_request, help="pairs per estimate call and per request (default %(default)s)")
    parser.add_argument("--concurrency", type=int, default=defaults.concurrency, help="clients of the flow service (default %(default)s)")
    parser.add_argument("--raft-small", action="store_true", help="also torchvision raft_small with random weights at the sizes it takes (>= 128, multiple of 8): speed only")
    add_timing_flags(parser, defaults.timing)
    parser.add_argument("--quick", action="store_true", help="CI mode, well under a minute: dis ultrafast and medium at 64 px, 2 clients, 0.3 s windows (overrides those flags)")
    parser.add_argument("--out", type=Path, help="also write the markdown report here (and the config as <out>.json)")
    args = parser.parse_args(argv)
    unknown = [p for p in args.presets if p not in DIS_PRESETS]
    if unknown or not args.presets:
        parser.error(f"--presets must be taken from {', '.join(DIS_PRESETS)}, got {','.join(args.presets) or 'none'}")
    if args.pairs_per_request < 1 or args.concurrency < 1:
        parser.error("--pairs-per-request and --concurrency must be >= 1")
    timing = timing_from_args(parser, args)
    config = FlowBenchConfig(
        presets=args.presets, sizes=args.sizes, pairs_per_request=args.pairs_per_request, concurrency=args.concurrency,
        raft_small=args.raft_small, timing=timing, quick=args.quick,
    )
    if args.quick:
        config = replace(config, presets=("ultrafast", "medium"), sizes=(64,), concurrency=2, raft_small=False, timing=QUICK_TIMING)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
