"""Reward-model training speed (`dance.reward.train`'s step) by torch threads, OpenMP wait policy and batches drawn ahead.

    python -m bench.reward_train --out bench/results/reward_train.md
    python -m bench.reward_train --variants 1,2,2s --beside-busy --rounds 3
    python -m bench.reward_train --variants 2,2a,2,2a --rounds 3
    python -m bench.reward_train --quick

Each variant trains the `small` config on the store (`make demo`'s by default) for ``--steps``
optimisation steps after ``--warmup`` steps, in a fresh process (OpenMP reads its wait policy
once, when torch loads), and times each step in two parts: drawing the batch (pairs read,
cropped, music windows cut) and the model's update. A variant is a thread count (`--threads`), with ``s`` after those whose
idle OpenMP threads spin as OpenMP does when ``OMP_WAIT_POLICY`` is unset (torch loaded before
`dance`, which sets it to PASSIVE otherwise), and with ``a`` after those whose next batch is
drawn on a thread while the model trains on this one (`Trainer`'s ``prefetch``, what
`dance.reward.train` does; the others draw each batch in turn, and only they time the two parts
apart). The variants run in turn, round after round, so that
a machine shared with other work slows them alike; the table gives each one's median over the
rounds. With ``--beside-busy`` every variant also runs beside a process that keeps one core busy,
as a second training or a simulator would.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from bench.common import BenchError, bench_main, fmt, machine_info, markdown_table, report_header, write_report

PROG = "python -m bench.reward_train"

# The measuring process. torch loads before `dance`, so OpenMP takes the wait policy of the
# environment the variant gives it, and not the PASSIVE that `dance` sets where there is none.
CHILD = """
import json, sys, time
import torch
settings = json.loads(sys.argv[1])
from dance.music import FEATURE_VERSION
from dance.reward.config import load_config
from dance.reward.dataset import PairSource, open_store
from dance.reward.train import Trainer
torch.set_num_threads(settings["threads"])
torch.manual_seed(0)
config = load_config("small").with_train(batch_size=settings["batch_size"])
config = config.with_train(steps=settings["warmup"] + settings["steps"])
trainer = Trainer(config, PairSource(open_store(settings["data"], FEATURE_VERSION), "train"), torch.device("cpu"),
                  prefetch=settings["ahead"])
for _ in range(settings["warmup"]):
    trainer.step()
parts = {"batch": [], "update": [], "step": []}
for _ in range(settings["steps"]):
    started = time.perf_counter()
    if settings["ahead"]:
        trainer.step()
    else:
        batch = trainer.next_batch()
        drawn = time.perf_counter()
        trainer.update(batch)
        parts["batch"].append(drawn - started)
        parts["update"].append(time.perf_counter() - drawn)
    parts["step"].append(time.perf_counter() - started)
trainer.close()
print(json.dumps(parts))
"""


@dataclass(frozen=True)
class RewardTrainConfig:
    """Everything that shapes a reward_train run; saved as <out>.json next to the report."""

    data: str = "demo-out/store"
    # (torch threads, spin, ahead): spin = OpenMP's own wait policy, as before `dance` set PASSIVE;
    # ahead = the next batch drawn on a thread during the update
    variants: tuple[tuple[int, bool, bool], ...] = ((1, False, False), (2, False, False), (2, True, False), (2, False, True))
    steps: int = 20
    warmup: int = 3
    rounds: int = 2
    batch_size: int = 128
    beside_busy: bool = False
    quick: bool = False


def variant_name(variant: tuple[int, bool, bool]) -> str:
    threads, spin, ahead = variant
    return f"{threads}{'s' if spin else ''}{'a' if ahead else ''}"


def step_seconds(config: RewardTrainConfig, variant: tuple[int, bool, bool]) -> dict[str, list[float]]:
    """Seconds of each timed ``step`` of one variant, in a fresh process, and (batches drawn in
    turn only) its two parts: ``batch`` (`Trainer.next_batch`: pairs drawn, cropped, timbre
    dropout) and ``update`` (`Trainer.update`: forward, backward, optimizer)."""
    threads, spin, ahead = variant
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if not spin:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    settings = {"threads": threads, "ahead": ahead, "data": config.data, "batch_size": config.batch_size,
                "warmup": config.warmup, "steps": config.steps}  # fmt: skip
    done = subprocess.run([sys.executable, "-c", CHILD, json.dumps(settings)], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise BenchError(f"variant {variant_name(variant)} failed (exit {done.returncode}):\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


class BusyCore:
    """A process that keeps one core busy while the block runs."""

    def __enter__(self) -> BusyCore:
        self.process = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.process.kill()
        self.process.wait()


def run(config: RewardTrainConfig, out: Path | None, command: str) -> None:
    store = Path(config.data)
    if not (store / "manifest.json").exists():
        raise BenchError(f"no store at {store} (no manifest.json): run `make demo` (or python -m dance.data.extract) first, or give --data")
    machine = machine_info()
    neighbours = ("none", "a busy core") if config.beside_busy else ("none",)
    # (neighbour, variant) -> each round's median step, drawing of the batch and update
    medians: dict[tuple[str, tuple[int, bool, bool]], list[tuple[float, float, float]]] = {}
    for round_index in range(config.rounds):
        for neighbour in neighbours:
            for variant in config.variants:
                print(f"[reward_train] round {round_index + 1}/{config.rounds}, beside {neighbour}, variant {variant_name(variant)} ...", file=sys.stderr, flush=True)
                if neighbour == "none":
                    seconds = step_seconds(config, variant)
                else:
                    with BusyCore():
                        seconds = step_seconds(config, variant)
                medians.setdefault((neighbour, variant), []).append(
                    tuple(statistics.median(seconds[part]) if seconds[part] else float("nan") for part in ("step", "batch", "update")))
    base = statistics.median(r[0] for r in medians[("none", config.variants[0])])
    rows = []
    for (neighbour, variant), per_round in medians.items():
        step, batch, update = (statistics.median(r[k] for r in per_round) for k in range(3))
        threads, spin, ahead = variant
        rows.append((variant_name(variant), threads, "spin (OpenMP's default)" if spin else "passive", "ahead" if ahead else "in turn",
                     neighbour, fmt(step * 1000), " / ".join(fmt(r[0] * 1000) for r in per_round),
                     "-" if ahead else fmt(batch * 1000), "-" if ahead else fmt(update * 1000),
                     fmt(config.batch_size / step), fmt(step / base, 2)))
    table = markdown_table(["variant", "torch threads", "OpenMP wait", "next batch drawn", "beside", "ms a step (median of rounds)", "each round's median",
                            "of it: drawing the batch, ms", "forward, backward, update, ms", "pairs/s",
                            f"time vs {variant_name(config.variants[0])} alone"], rows)
    write_report("\n".join([report_header("Reward-model training step, `small` config, by torch threads, OpenMP wait policy and batches drawn ahead", command, config, machine), table]),
                 out, config, machine, command)


def _variants(text: str) -> tuple[tuple[int, bool, bool], ...]:
    variants = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        digits = part.rstrip("sa")
        flags = part[len(digits):]
        if not digits.isdigit() or int(digits) < 1 or flags not in ("", "s", "a", "sa"):
            raise argparse.ArgumentTypeError(f"expected thread counts like 1,2,2s,2a (s: OpenMP's spinning wait, a: the next batch "
                                             f"drawn ahead; both: sa), got {part!r}")
        variants.append((int(digits), "s" in flags, "a" in flags))
    if not variants:
        raise argparse.ArgumentTypeError("give at least one variant, such as 1,2,2s")
    return tuple(variants)


def parse_args(argv: Sequence[str] | None) -> tuple[RewardTrainConfig, Path | None]:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    d = RewardTrainConfig()
    parser.add_argument("--data", default=d.data, help="training store, as dance.data.extract writes it (default: %(default)s, what `make demo` builds)")
    parser.add_argument("--variants", type=_variants, default=d.variants,
                        help="comma-separated torch thread counts, with an s after those whose idle OpenMP threads spin (OMP_WAIT_POLICY unset, as before "
                             "`dance` set it to PASSIVE) and an a after those that draw the next batch on a thread during the update, as "
                             "dance.reward.train does (sa: both); the first is the baseline of the ratios (default 1,2,2s,2a)")
    parser.add_argument("--steps", type=int, default=d.steps, help="timed optimisation steps per variant and round (default %(default)s)")
    parser.add_argument("--warmup", type=int, default=d.warmup, help="untimed steps before them (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=d.rounds, help="rounds of all variants in turn; the table gives the median (default %(default)s)")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="pairs per step (default %(default)s, the small config's)")
    parser.add_argument("--beside-busy", action="store_true", help="also run every variant beside a process that keeps one core busy")
    parser.add_argument("--quick", action="store_true", help="2 timed steps of 16 pairs, one round: checks the bench runs, not a figure")
    parser.add_argument("--out", type=Path, help="also write the report here (and its config as .json)")
    args = parser.parse_args(argv)
    for flag in ("steps", "rounds", "batch_size"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1")
    if args.warmup < 0:
        parser.error("--warmup must be >= 0")
    config = RewardTrainConfig(data=args.data, variants=args.variants, steps=args.steps, warmup=args.warmup, rounds=args.rounds,
                               batch_size=args.batch_size, beside_busy=args.beside_busy)
    if args.quick:
        config = replace(config, steps=2, warmup=1, rounds=1, batch_size=16, quick=True)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
