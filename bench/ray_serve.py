"""The reward service on Ray Serve against one plain service, and a replica killed under load.

    python -m bench.ray_serve --out bench/results/ray_serve.md
    python -m bench.ray_serve --quick

Closed-loop load (bench.common.run_closed_loop: each client sends a request, waits for the
answer, sends the next) of ``--clients`` clients, each request ``--items`` flows scored against
music windows, first on one ``python -m services.reward`` process, then on the Ray Serve
application (services.cluster, deploy/ray/serve.yaml's arguments) with ``--replicas`` reward
replicas on a Ray head started here on loopback, once per ``--ingress`` (Serve's HTTP ingress:
HAProxy forwarding to each replica's own HTTP server, as deploy/ray/serve.yaml asks, or Serve's
Python proxy); the ratio Ray / plain is the Ray path's cost where Ray cannot add cores. Then,
on the first ingress, the same clients for ``--kill-run-s`` seconds while one reward replica is
killed (ray.kill) a third of the way in: every request must still be answered (RewardClient's
retries), and the report says how long the replacement took to answer.
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import yaml

from bench.common import (
    REPO,
    BenchError,
    LoadLevel,
    ServiceProcess,
    WindowTiming,
    add_timing_flags,
    bench_main,
    ensure_model,
    fmt,
    free_port,
    machine_info,
    markdown_table,
    reference_line,
    report_header,
    run_closed_loop,
    timing_from_args,
    write_report,
)

PROG = "python -m bench.ray_serve"
QUICK_TIMING = WindowTiming(window_s=0.5, warmup_s=0.5, max_windows=3)
SERVE_CONFIG = REPO / "deploy" / "ray" / "serve.yaml"
OVERHEAD_TARGET = 0.15
INGRESS_NAMES = {"haproxy": "HAProxy ingress (direct to replicas)", "proxy": "Serve's Python proxy"}
FLOW_SIDE = 24


@dataclass(frozen=True)
class Config:
    clients: int = 16
    items: int = 8
    replicas: int = 2
    ray_cpus: int = 2
    kill_run_s: float = 30.0
    model_dir: str | None = None
    timing: WindowTiming = WindowTiming()
    ingresses: tuple[str, ...] = ("haproxy", "proxy")


def _inputs(items: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((items, 2, FLOW_SIDE, FLOW_SIDE)) * 2).astype(np.float32), rng.standard_normal((items, 121, 35)).astype(np.float32)


def _closed_loop(url: str, config: Config) -> LoadLevel:
    from flowdance_client import RewardClient

    flows, windows = _inputs(config.items, 0)
    return run_closed_loop(
        lambda: RewardClient(url), lambda client: client.reward(flows=flows, windows=windows),
        concurrency=config.clients, items_per_request=config.items, timing=config.timing, metrics_url=url,
    )


def ray_args(model_dir: Path, config: Config) -> dict:
    """deploy/ray/serve.yaml's arguments with this machine's model and ``replicas`` fixed replicas
    sharing ``ray_cpus`` (Ray reserves no more CPUs than there are for them, the flow replica and Serve)."""
    (app,) = yaml.safe_load(SERVE_CONFIG.read_text())["applications"]
    args = app["args"]
    args["reward"] = {**args["reward"], "model_dir": str(model_dir), "log_level": "warning"}
    share = config.ray_cpus / (config.replicas + 1)
    return {**args, "min_replicas": config.replicas, "max_replicas": config.replicas, "cpus_per_replica": share, "flow_cpus_per_replica": share / 2}


@dataclass(frozen=True)
class KillRun:
    answered: int
    failed: int
    first_failure: str
    replaced_after_s: float | None


def kill_under_load(url: str, config: Config) -> KillRun:
    """``clients`` clients for ``kill_run_s`` s; a third of the way in, one replica is killed."""
    import ray

    from flowdance_client import RewardClient
    from services.cluster.app import REPLICA_HEADER

    header = REPLICA_HEADER.decode()
    flows, windows = _inputs(config.items, 1)
    seen: dict[str, float] = {}
    counts = collections.Counter()
    failures: list[str] = []
    lock = threading.Lock()
    stop = threading.Event()

    def note(response: httpx.Response) -> None:
        if response.status_code == 200 and response.request.url.path == "/reward":
            with lock:
                seen.setdefault(response.headers.get(header, "?"), time.monotonic())

    def client_loop() -> None:
        with RewardClient(url) as client:
            client._http.event_hooks["response"].append(note)
            while not stop.is_set():
                try:
                    client.reward(flows=flows, windows=windows)
                    outcome = "answered"
                except Exception as exc:  # noqa: BLE001 - every failure is what this run counts
                    outcome = "failed"
                    with lock:
                        failures.append(f"{type(exc).__name__}: {exc}")
                with lock:
                    counts[outcome] += 1

    threads = [threading.Thread(target=client_loop, daemon=True) for _ in range(config.clients)]
    for thread in threads:
        thread.start()
    time.sleep(config.kill_run_s / 3)
    with lock:
        victim = sorted(seen)[0]
        before = set(seen)
    ray.kill(ray.get_actor(victim, namespace="serve"), no_restart=True)
    killed_at = time.monotonic()
    time.sleep(config.kill_run_s * 2 / 3)
    stop.set()
    for thread in threads:
        thread.join(timeout=120)
    new = [t for replica, t in seen.items() if replica not in before]
    return KillRun(counts["answered"], counts["failed"], failures[0] if failures else "", min(new) - killed_at if new else None)


def run(config: Config, out: Path | None, command: str) -> None:
    from services.cluster.local import deploy, local_cluster

    machine = machine_info()
    with tempfile.TemporaryDirectory(prefix="flowdance-bench-ray-") as workdir:
        model_dir = ensure_model(Path(config.model_dir) if config.model_dir else None, Path(workdir))
        reference = reference_line(model_dir)
        # Its defaults (onnxruntime threads across all cores), and the replicas' one thread per
        # operator: the better of the two is what Ray is measured against.
        plains = {}
        for threads in (0, 1):
            print(f"one plain reward service, ort_intra_op_threads {threads} ...", file=sys.stderr)
            with ServiceProcess("services.reward", {"model_dir": str(model_dir), "ort_intra_op_threads": threads}, Path(workdir) / "reward.log") as url:
                plains[threads] = _closed_loop(url, config)
        plain = max(plains.values(), key=lambda level: level.items_per_s)
        on_ray: dict[str, LoadLevel] = {}
        for ingress in config.ingresses:
            print(f"Ray Serve, {config.replicas} reward replicas, ingress {ingress} ...", file=sys.stderr)
            with local_cluster(num_cpus=config.ray_cpus, http_port=free_port(), ingress=ingress) as url:
                deploy(ray_args(model_dir, config))
                with httpx.Client() as probe:
                    deadline = time.monotonic() + 120
                    while probe.get(f"{url}/readyz").status_code != 200:
                        if time.monotonic() > deadline:
                            raise BenchError(f"the Ray Serve application ({ingress} ingress) was not ready after 120 s")
                        time.sleep(0.5)
                on_ray[ingress] = _closed_loop(url, config)
                if ingress == config.ingresses[0]:
                    print(f"killing a replica under load ({config.kill_run_s:g} s) ...", file=sys.stderr)
                    kill = kill_under_load(url, config)

    def row(name: str, level: LoadLevel) -> list:
        return [name, fmt(level.items_per_s, 0), fmt(level.requests_per_s, 0), " / ".join(fmt(x) for x in level.latency_ms), level.errors, level.stability.describe()]

    rows = [row(f"one plain service (python -m services.reward), ort_intra_op_threads {threads}", level) for threads, level in plains.items()]
    rows += [row(f"Ray Serve, {INGRESS_NAMES[ingress]}, {config.replicas} reward replicas (ort_intra_op_threads 1) + flow + track board", level)
             for ingress, level in on_ray.items()]
    ratios = [f"{INGRESS_NAMES[ingress]} **{level.items_per_s / plain.items_per_s:.2f}x**" for ingress, level in on_ray.items()]
    first = on_ray[config.ingresses[0]].items_per_s / plain.items_per_s
    replaced = f"{kill.replaced_after_s:.1f} s" if kill.replaced_after_s is not None else f"not within the run's last {config.kill_run_s * 2 / 3:.0f} s"
    text = "\n".join([
        report_header("Reward service on Ray Serve vs one plain service", command, config, machine),
        reference,
        f"{config.clients} clients x {config.items} items per request (flows {FLOW_SIDE}x{FLOW_SIDE} against music windows), closed loop.",
        "",
        markdown_table(["configuration", "items/s", "requests/s", "p50 / p90 / p99 ms", "errors", "windows"], rows),
        f"Ray / the better plain service: {', '.join(ratios)}. The Ray path's overhead with {INGRESS_NAMES[config.ingresses[0]]}: "
        f"{100 * max(0.0, 1 - first):.0f} % (target <= {100 * OVERHEAD_TARGET:.0f} %: {'met' if 1 - first <= OVERHEAD_TARGET else 'missed'}). "
        f"The replicas run deploy/ray/serve.yaml's arguments on {config.ray_cpus} CPUs of Ray's.",
        "",
        markdown_table(["replica killed under load", "ingress", "requests answered", "failed", "replacement answering after"],
                       [[f"{config.clients} clients, {config.kill_run_s:g} s, kill at {config.kill_run_s / 3:.0f} s", INGRESS_NAMES[config.ingresses[0]], kill.answered, kill.failed, replaced]]),
        f"First failure: {kill.first_failure}" if kill.failed else "Zero failed requests across the kill.",
    ])
    write_report(text + "\n", out, config, machine, command)


def parse_args(argv: Sequence[str] | None) -> tuple[Config, Path | None]:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=Config.clients, help="concurrent closed-loop clients (default %(default)s)")
    parser.add_argument("--items", type=int, default=Config.items, help="items per request (default %(default)s)")
    parser.add_argument("--replicas", type=int, default=Config.replicas, help="reward replicas of the Ray deployment (default %(default)s)")
    parser.add_argument("--ray-cpus", type=int, default=Config.ray_cpus, help="CPUs of the local Ray head (default %(default)s)")
    parser.add_argument("--kill-run-s", type=float, default=Config.kill_run_s, help="length of the run during which a replica is killed, s (default %(default)s)")
    parser.add_argument("--model-dir", help="exported model to serve (default: an untrained small export in a temp dir)")
    parser.add_argument("--ingress", default=",".join(Config.ingresses),
                        help="Serve HTTP ingresses to measure, comma-separated, each on its own Ray head: haproxy (HAProxy to each replica's HTTP server, "
                             "deploy/ray/serve.yaml's), proxy (Serve's Python proxy); the replica is killed on the first (default %(default)s)")
    parser.add_argument("--quick", action="store_true", help="short windows and a 15 s kill run (CI)")
    parser.add_argument("--out", type=Path, help="also write the report here (and its config as .json beside it)")
    add_timing_flags(parser, Config.timing)
    args = parser.parse_args(argv)
    if min(args.clients, args.items, args.replicas, args.ray_cpus) < 1 or args.kill_run_s <= 0:
        parser.error("--clients, --items, --replicas and --ray-cpus must be >= 1 and --kill-run-s > 0")
    ingresses = tuple(name.strip() for name in args.ingress.split(",") if name.strip())
    if not ingresses or set(ingresses) - set(INGRESS_NAMES) or len(set(ingresses)) < len(ingresses):
        parser.error(f"--ingress: a comma-separated list of distinct names from {', '.join(INGRESS_NAMES)}, got {args.ingress!r}")
    timing = QUICK_TIMING if args.quick else timing_from_args(parser, args)
    config = Config(args.clients, args.items, args.replicas, args.ray_cpus, 15.0 if args.quick else args.kill_run_s, args.model_dir, timing, ingresses)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
