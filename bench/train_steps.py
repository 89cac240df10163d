"""CartPole PPO training speed in-process with `make demo`'s flags, and what threads buy.

    python -m bench.train_steps --out bench/results/train_steps.md
    python -m bench.train_steps --services --variants 1x1 --out bench/results/train_steps_services.md
    python -m bench.train_steps --quick

Each variant trains the demo's CartPole (8 envs in this process, rollouts of 2048 steps per env,
batches of 2048, 64 px frames, the reward model scored here: `clients.rl.train` with
``--vec-env dummy --reward-model``) from the same seed for ``--rollouts`` rollouts, and times
the last one with the PPO update after it: env steps per second of training as the progress bar
counts them. Variants differ only in ``--torch-threads`` (the PPO learner while it collects a
rollout), ``--update-threads`` (its update after the rollout; 0: every core), ``--reward-threads``
(the reward model's ONNX runs and DIS pairs) and ``--overlap-reward`` (a step scored on threads
while the next one is made, or waited for); they run one after another
in this process, so their ratios compare like with like on a machine shared with other work.
With ``--services`` the same training also runs through a reward service started on loopback
(`RewardClient`, each frame sent once over the /streams/ws WebSocket, as `train --reward-url`
does, and over POST /streams), waiting for each reward and overlapped.

The report also gives the flow encoder's own in-process rate at batch 8 on one thread: machines
of one kind differ by up to 3x, and that figure says which one a report came from. And it gives
the CPU that the reward alone costs an env step (DIS, the flow encoder, the cosine), and so the
most env steps/s the cores could train at if nothing else ran; the last column is each rate
over that bound.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from bench.common import (
    ServiceProcess,
    bench_main,
    ensure_model,
    fmt,
    machine_info,
    markdown_table,
    reference_line,
    report_header,
    write_report,
    write_song,
)

PROG = "python -m bench.train_steps"
SERVICE = {"websocket": "the reward service (/streams/ws)", "http": "the reward service (POST /streams)"}


@dataclass(frozen=True)
class TrainStepsConfig:
    """Everything that shapes a train_steps run; saved as <out>.json next to the report."""

    # (torch threads, reward threads, overlap, update threads; 0: every core)
    variants: tuple[tuple[int, int, bool, int], ...] = ((1, 1, False, 1), (1, 1, True, 1), (1, 1, False, 0), (1, 1, True, 0), (1, 2, True, 0))
    n_envs: int = 8
    n_steps: int = 2048
    batch_size: int = 2048
    frame_size: int = 64
    rollouts: int = 2
    model_dir: str | None = None
    quick: bool = False
    services: bool = False
    # The policy and value MLPs' hidden layers, each run with every variant; (): train's default.
    net_archs: tuple[tuple[int, ...], ...] = ((),)


def timed_training(config: TrainStepsConfig, music: Path, model: Path, out: Path, torch_threads: int, reward_threads: int, overlap: bool,
                   update: int = 0, reward_url: str | None = None, stream_transport: str = "auto", net_arch: tuple[int, ...] = ()) -> float:
    """Env steps/s of the last rollout plus its PPO update, for one variant: the reward model in
    this process, or, with ``reward_url``, the reward service there (frame streams over
    ``stream_transport``)."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from clients.rl.config import TrainConfig
    from clients.rl.train import UpdateThreads, connect, load_library, make_model, make_vec_env, update_threads

    steps = config.n_envs * config.n_steps
    train_config = TrainConfig(
        env="cartpole", music=str(music), store=str(out / "no-store"), out=str(out), n_envs=config.n_envs,
        **({"reward_url": reward_url, "stream_transport": stream_transport} if reward_url else {"reward_model": str(model)}),
        vec_env="dummy", total_steps=steps * config.rollouts, ppo_n_steps=config.n_steps, batch_size=config.batch_size,
        frame_size=config.frame_size, seed=0, torch_threads=torch_threads, reward_threads=reward_threads, overlap_reward=overlap,
        update_threads=update, **({"net_arch": list(net_arch)} if net_arch else {}),
    )
    starts: list[float] = []

    class RolloutClock(BaseCallback):
        def _on_rollout_start(self) -> None:
            starts.append(time.perf_counter())

        def _on_step(self) -> bool:
            return True

    torch.set_num_threads(torch_threads)
    client, _ = connect(train_config)
    try:
        library = load_library(train_config, client)
        venv = make_vec_env(train_config, library, client, None)
        try:
            learner = make_model(train_config, venv, "ppo")
            learner.learn(total_timesteps=train_config.total_steps, callback=[RolloutClock(), UpdateThreads(torch_threads, update_threads(train_config))])
            return steps / (time.perf_counter() - starts[-1])
        finally:
            venv.close()
    finally:
        client.close()


def run(config: TrainStepsConfig, out: Path | None, command: str) -> None:
    import torch

    from dance import usable_cores

    machine = machine_info()
    threads_before = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix="flowdance-train-steps-") as work:
        folder = Path(work)
        model = ensure_model(Path(config.model_dir) if config.model_dir else None, folder)
        music = folder / "music"
        music.mkdir()
        song = write_song(music, seconds=20.0)
        reference = reference_line(model)
        reward_ms = reward_ms_per_env_step(model, song, config)
        # A list: a variant given twice is run and shown twice.
        rates: list[tuple[tuple[int, int | str, bool, int], tuple[int, ...], float]] = []
        for net_arch in config.net_archs:
            for torch_threads, reward_threads, overlap, update in config.variants:
                print(f"[train_steps] torch threads {torch_threads}, update threads {update or 'all'}, reward threads {reward_threads}, overlap {overlap}, "
                      f"MLP {_arch_name(net_arch)} ...", file=sys.stderr, flush=True)
                run_dir = folder / f"run-{len(rates)}"
                rate = timed_training(config, music, model, run_dir, torch_threads, reward_threads, overlap, update, net_arch=net_arch)
                rates.append(((torch_threads, reward_threads, overlap, update), net_arch, rate))
        if config.services:
            # The service as `make demo` starts it (its default threads) on the same cores.
            with ServiceProcess("services.reward", {"model_dir": str(model)}, folder / "reward.log") as url:
                for transport in SERVICE:
                    for overlap in (False, True):
                        print(f"[train_steps] torch threads 1, the reward service over {transport}, overlap {overlap} ...", file=sys.stderr, flush=True)
                        rate = timed_training(config, music, model, folder / f"run-service-{transport}-{overlap}", 1, 1, overlap,
                                              reward_url=url, stream_transport=transport, net_arch=config.net_archs[0])
                        rates.append(((1, SERVICE[transport], overlap, 0), config.net_archs[0], rate))
    torch.set_num_threads(threads_before)
    base = rates[0][2]
    cores = usable_cores()
    bound = cores * 1000.0 / reward_ms
    reward_line = (f"The reward alone, scored in this process as `--reward-threads 1` scores it (DIS on {config.n_envs} pairs of {config.frame_size} px CartPole frames, "
                   f"the flow encoder at batch {config.n_envs}, the cosine): {reward_ms:.2f} ms of CPU an env step. With the "
                   f"{cores} cores doing nothing else, training could make at most {fmt(bound)} env steps/s: the simulators, their drawing, the "
                   "policy and PPO's update come on top.\n")
    rows = [(t, u or f"{cores} (default)", r, "overlapped" if o else "waited for", _arch_name(arch), fmt(rate), fmt(rate / base, 2), fmt(rate / bound, 2))
            for (t, r, o, u), arch, rate in rates]
    first = config.variants[0]
    table = markdown_table(["torch threads", "update threads", "reward threads", "each step's reward", "policy MLP", "env steps/s",
                            f"vs {_variant_name(first)}, {_arch_name(config.net_archs[0])}", "vs the reward alone's bound"], rows)
    write_report("\n".join([report_header("CartPole PPO training speed, in-process reward, the demo's flags", command, config, machine), reference, reward_line, table]),
                 out, config, machine, command)


def reward_ms_per_env_step(model: Path, song: Path, config: TrainStepsConfig) -> float:
    """CPU milliseconds of one env step's reward, scored in this process for ``config.n_envs``
    envs at once with one thread per stage, as `--reward-model` with `--reward-threads 1` scores
    it: DIS flow of CartPole frame pairs, the flow encoder and the cosine with the song's z^m.
    The cores' CPU over this is a ceiling on the in-process training rate that no overlap can
    lift."""
    import numpy as np

    from bench.common import WindowTiming, in_process_rate
    from clients.rl.envs.cartpole import draw_cartpole
    from clients.rl.local_reward import LocalRewardModel

    size, n = config.frame_size, config.n_envs
    # A cart nudged 0.02 m and its pole 0.01 rad between the two frames: the motion a step makes.
    positions = np.linspace(-1.0, 1.0, n)
    frames = np.stack([[draw_cartpole(x, 0.1, 0.5, size, size), draw_cartpole(x + 0.02, 0.11, 0.5, size, size)] for x in positions])
    scorer = LocalRewardModel(model, threads=1)
    track = scorer.register_track(song)
    track_frames = np.arange(n) + 30

    calls = 0

    def work() -> int:
        nonlocal calls
        scorer.reward(frames=frames, track_ids=[track.track_id] * n, track_frames=track_frames)
        calls += 1
        return 1

    # The process's CPU, not wall time: on shared cores a step waits for CPU it does not use, and
    # the CPU counts every thread a stage runs on.
    started_cpu = time.process_time()
    in_process_rate(work, WindowTiming())
    return 1000.0 * (time.process_time() - started_cpu) / (calls * n)


def _arch_name(net_arch: tuple[int, ...]) -> str:
    from clients.rl.config import TrainConfig

    return "x".join(map(str, net_arch)) if net_arch else "x".join(map(str, TrainConfig().net_arch)) + " (train's default)"


def _net_archs(text: str) -> tuple[tuple[int, ...], ...]:
    """Hidden layer sizes joined by x, comma-separated: ``64x64,256x256``; ``default``: train's."""
    archs = []
    for part in text.split(","):
        part = part.strip()
        try:
            sizes = () if part == "default" else tuple(int(x) for x in part.split("x"))
        except ValueError:
            sizes = (0,)
        if any(size < 1 for size in sizes):
            raise argparse.ArgumentTypeError(f"expected hidden layer sizes joined by x, comma-separated (such as 64x64,256x256, or default), got {text!r}")
        archs.append(sizes)
    return tuple(archs)


def _variant_name(variant: tuple[int, int, bool, int]) -> str:
    torch_threads, reward_threads, overlap, update = variant
    return f"torch {torch_threads} / update {update or 'all'} / reward {reward_threads} / {'overlapped' if overlap else 'waited for'}"


def _variants(text: str) -> tuple[tuple[int, int, bool, int], ...]:
    """``TORCHxREWARD`` (each reward waited for) or ``TORCHxREWARDo`` (overlapped), each with an
    optional ``/UPDATE`` (the update's torch threads; none: every core), comma-separated."""
    usage = ("expected TORCHxREWARD thread counts, each >= 1, with an o after those whose rewards overlap the next step "
             f"and an optional /UPDATE thread count, such as 1x1/1,1x1o,2x2o/2; got {text!r}")
    variants = []
    for part in text.split(","):
        part, _, update = part.strip().partition("/")
        overlap = part.endswith("o")
        try:
            counts = tuple(int(x) for x in part.removesuffix("o").split("x"))
            update_count = int(update) if update else 0
        except ValueError:
            raise argparse.ArgumentTypeError(usage) from None
        if len(counts) != 2 or min(counts) < 1 or (update and update_count < 1):
            raise argparse.ArgumentTypeError(usage)
        variants.append((*counts, overlap, update_count))
    return tuple(variants)


def parse_args(argv: Sequence[str] | None) -> tuple[TrainStepsConfig, Path | None]:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    defaults = TrainStepsConfig()
    parser.add_argument("--variants", type=_variants, default=defaults.variants,
                        help="comma-separated TORCHxREWARD thread counts, with an o after those whose rewards are scored while the next step is made "
                             "(--overlap-reward true) and an optional /UPDATE, the torch threads of PPO's update (--update-threads; none: every core); "
                             "the first is the baseline of the ratios (default 1x1/1,1x1o/1,1x1,1x1o,1x2o)")
    parser.add_argument("--rollouts", type=int, default=defaults.rollouts, help="rollouts per variant; the last one is timed (default %(default)s)")
    parser.add_argument("--model-dir", help="exported model (default: an untrained small export in a temp dir)")
    parser.add_argument("--services", action="store_true", help="also train through a reward service started on loopback (RewardClient, frame streams over its WebSocket and over POST /streams), torch threads 1, each reward waited for and overlapped")
    parser.add_argument("--net-archs", type=_net_archs, default=defaults.net_archs,
                        help="policy and value MLPs to train, each with every variant: hidden layer sizes joined by x, comma-separated "
                             "(such as 64x64,256x256; default: train's own); the first is the ratios' baseline, and the services runs use it")
    parser.add_argument("--quick", action="store_true", help="2 envs, rollouts of 64 steps: checks the bench runs, not a figure")
    parser.add_argument("--out", type=Path, help="also write the report here (and its config as .json)")
    args = parser.parse_args(argv)
    if args.rollouts < 2:
        parser.error("--rollouts must be >= 2: the first one warms up")
    config = TrainStepsConfig(variants=args.variants, rollouts=args.rollouts, model_dir=args.model_dir, services=args.services, net_archs=args.net_archs)
    if args.quick:
        config = replace(config, n_envs=2, n_steps=64, batch_size=64, frame_size=32, quick=True)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
