"""Several training runs on a Ray cluster: ``python -m clients.rl.ray_train --address HOST:6379 --seeds 0,1,2 --out runs/sweep -- ur5 --reward-url http://HOST:8000``.

Each run (a seed, or a seed of one of several ``--configs``) is a Ray task that runs
``python -m clients.rl.train`` in-process with the arguments after ``--``, plus its own
``--seed`` and ``--out <out>/<run>``: every run writes its run folder as a lone trainer does,
on the node that ran it (use a folder every node shares, or one machine). Point the runs at a
shared reward service, e.g. the Ray Serve application of deploy/ray/serve.yaml. Tasks are named
``train <run>``: the Ray dashboard lists them with their state, and their logs hold each
trainer's progress bar and messages. The nodes need flowdance installed (the ``ray`` extra).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import ray

from clients.rl import train

OWN_FLAGS = ("--seed", "--out")


@dataclass(frozen=True)
class Run:
    """One training run: its name (the folder under ``--out``) and the trainer's arguments."""

    name: str
    argv: list[str]


@dataclass(frozen=True)
class Outcome:
    run: Run
    exit_code: int
    seconds: float


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 0,1,2, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct seeds, got {text!r}")
    return seeds


def _configs(text: str) -> list[Path]:
    paths = [Path(part) for part in text.split(",") if part.strip()]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise argparse.ArgumentTypeError(f"no such config file: {', '.join(missing)}")
    if len({p.stem for p in paths}) != len(paths):
        raise argparse.ArgumentTypeError("config files need distinct names (each names its runs' folders)")
    return paths


def plan_runs(seeds: list[int], configs: list[Path], out: Path, train_args: list[str]) -> list[Run]:
    """Every seed of every config (or of the arguments alone), each with its own absolute folder."""
    runs = []
    for config in configs or [None]:
        for seed in seeds:
            name = f"{config.stem}-seed{seed}" if config else f"seed{seed}"
            extra = ["--config", str(config.resolve())] if config else []
            runs.append(Run(name, [*train_args, *extra, "--seed", str(seed), "--out", str((out / name).resolve())]))
    return runs


@ray.remote
def train_task(argv: list[str]) -> int:
    """``python -m clients.rl.train ARGV`` in a Ray worker; its exit code."""
    return train.main(argv)


def launch(runs: list[Run], cpus_per_run: float, gpus_per_run: float) -> list[Outcome]:
    """Runs every run as a Ray task on the connected cluster; reports each as it finishes."""
    started = time.monotonic()
    pending = {
        train_task.options(name=f"train {run.name}", num_cpus=cpus_per_run, num_gpus=gpus_per_run).remote(run.argv): run for run in runs
    }
    outcomes = []
    while pending:
        (done,), _ = ray.wait(list(pending), num_returns=1)
        run = pending.pop(done)
        try:
            code = ray.get(done)
        except ray.exceptions.RayError as exc:  # the worker died or the task raised: the run failed
            print(f"{run.name}: failed in Ray: {exc}", file=sys.stderr)
            code = 1
        outcomes.append(Outcome(run, code, time.monotonic() - started))
        print(f"{run.name}: exit {code} after {outcomes[-1].seconds:.0f} s, {len(pending)} still running", flush=True)
    return outcomes


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m clients.rl.ray_train",
        description="Several training runs on a Ray cluster: each seed (of each --configs file) is a Ray task running "
        "python -m clients.rl.train, which writes its run folder under --out.",
        epilog="Arguments after -- go to every run of python -m clients.rl.train (see its --help); they must not set "
        f"{', '.join(OWN_FLAGS)} (nor --config with --configs): this launcher sets them per run.",
    )
    parser.add_argument("--address", default="auto", help="Ray cluster to run on: HOST:PORT of its head (ray start --head), ray://HOST:10001, "
                        "auto (RAY_ADDRESS or the cluster on this machine) or local (a Ray instance on this machine's loopback for the runs' time, without dashboard) (default: auto)")
    parser.add_argument("--seeds", type=_seeds, default=[0], metavar="S,S,...", help="seeds to train, one run each (default: 0)")
    parser.add_argument("--configs", type=_configs, default=[], metavar="YAML,YAML,...", help="config files of clients.rl.train --config; "
                        "every seed runs with each (default: none, the arguments alone)")
    parser.add_argument("--out", type=Path, required=True, help="folder of the runs: <out>/seed<S>, or <out>/<config name>-seed<S> with --configs")
    parser.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs Ray reserves for each run (default: 1)")
    parser.add_argument("--gpus-per-run", type=float, default=0.0, help="GPUs Ray reserves for each run, for a learner on CUDA (default: 0)")
    parser.add_argument("train_args", nargs=argparse.REMAINDER, help="-- then the arguments of clients.rl.train")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    train_args = args.train_args[1:] if args.train_args[:1] == ["--"] else args.train_args
    flags = (*OWN_FLAGS, "--config") if args.configs else OWN_FLAGS
    own = [flag for flag in flags if any(word == flag or word.startswith(flag + "=") for word in train_args)]
    if own:
        parser.error(f"{', '.join(own)} after --: the launcher sets them per run (use --seeds, --configs, --out)")
    runs = plan_runs(args.seeds, args.configs, args.out, train_args)
    if args.address == "local":
        # "local" always starts a new instance; without an address Ray joins any cluster it finds here.
        ray.init(address="local", _node_ip_address="127.0.0.1", include_dashboard=False)
    else:
        ray.init(address=args.address)
    try:
        outcomes = launch(runs, args.cpus_per_run, args.gpus_per_run)
    finally:
        ray.shutdown()
    failed = [o.run.name for o in outcomes if o.exit_code != 0]
    print(f"{len(outcomes) - len(failed)} of {len(outcomes)} runs finished under {args.out}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
