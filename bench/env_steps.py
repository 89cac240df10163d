"""Training env steps per second with the full dance reward path, against the same pipeline
in-process and against the simulator alone.

    python -m bench.env_steps --out bench/results/env_steps.md
    python -m bench.env_steps --quick

For each agent (CartPole; UR5e when robosuite renders here) the same VecEnv of dancers (they
simulate and draw their frame inside ``step``) is stepped with random actions:

- simulator alone: physics + the frame each dancer draws, no reward;
- in-process: `clients.rl.reward_wrapper.DanceRewardVecEnv` with `clients.rl.local_reward.LocalRewardModel`
  (``train --reward-model``: DIS flow -> prepare_flow -> flow encoder ONNX -> cosine with the
  track's cached z, in this process);
- services: the same wrapper with `RewardClient` (the reward service computes the flow), sending
  each frame once over the /streams/ws WebSocket (as training does) or POST /streams, or frame
  pairs over POST /reward (the streams' baseline), and
  with `FlowClient` + `RewardClient` (flow service, then flows to the reward service over its
  /reward/ws WebSocket, as training does).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.common import (
    ServiceProcess,
    Stability,
    WindowTiming,
    add_timing_flags,
    bench_main,
    ensure_model,
    fmt,
    machine_info,
    markdown_table,
    reference_line,
    report_header,
    timing_from_args,
    windows_until_stable,
    write_report,
    write_song,
)
from clients.rl.local_reward import LocalRewardModel

PROG = "python -m bench.env_steps"
AGENTS = ("cartpole", "ur5")
QUICK_TIMING = WindowTiming(window_s=0.5, warmup_s=0.3, max_windows=4)
SONG_SECONDS = 20.0
MODES = ("simulator alone", "in-process reward", "services: reward, frame streams over a WebSocket", "services: reward, frame streams over HTTP",
         "services: reward, frame pairs", "services: flow + reward")


@dataclass(frozen=True)
class EnvStepsConfig:
    """Everything that shapes an env_steps run; saved as <out>.json next to the report."""

    agents: tuple[str, ...] = AGENTS
    cartpole_envs: int = 4
    ur5_envs: int = 2
    vec_env: str = "subproc"
    frame_size: int = 64
    timing: WindowTiming = field(default_factory=WindowTiming)
    model_dir: str | None = None
    quick: bool = False


def make_venv(agent: str, config: EnvStepsConfig, tracks: list[tuple[str, int]], env_options: dict | None = None):
    """The agent's VecEnv, as clients.rl.train makes it."""
    import functools

    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from clients.rl.envs import make_dance_env

    n = config.cartpole_envs if agent == "cartpole" else config.ur5_envs
    make = functools.partial(make_dance_env, agent, tracks=tracks, frame_size=config.frame_size, env_options=env_options)
    vec_cls = SubprocVecEnv if config.vec_env == "subproc" and n > 1 else DummyVecEnv
    venv = vec_cls([make] * n)
    venv.seed(0)
    return venv


def steps_per_second(venv, timing: WindowTiming) -> Stability:
    """Env steps/s (vector steps x envs) of ``venv`` under random actions."""
    venv.reset()
    space = venv.action_space
    rng = np.random.default_rng(0)
    space.seed(int(rng.integers(2**31)))

    def window(seconds: float) -> float:
        import time

        steps, start = 0, time.perf_counter()
        while True:
            venv.step(np.stack([space.sample() for _ in range(venv.num_envs)]))
            steps += venv.num_envs
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return steps / elapsed

    return windows_until_stable(window, timing)


def agent_rows(agent: str, config: EnvStepsConfig, urls: tuple[str, str], local: LocalRewardModel, song: Path, progress: Callable[[str], None]) -> list[list[str]]:
    from clients.rl.music_library import MusicLibrary
    from clients.rl.reward_wrapper import DanceRewardVecEnv
    from flowdance_client import FlowClient, RewardClient

    reward_url, flow_url = urls
    with RewardClient(reward_url) as client, FlowClient(flow_url) as flow_client:
        library = MusicLibrary.register(client, [song], progress=False)
        # The same track id on both paths (a content hash), so one VecEnv of dancers serves both.
        local_library = MusicLibrary.register(local, [song], progress=False)
        try:
            venv = make_venv(agent, config, library.episodes())
        except Exception as exc:  # robosuite/EGL missing or broken: say so instead of a traceback
            return [[agent, "-", f"{config.frame_size}px", mode, "-", "-", "-", f"not run: {type(exc).__name__}: {exc}"] for mode in MODES]
        wrappers = {
            "simulator alone": lambda: venv,
            "in-process reward": lambda: DanceRewardVecEnv(venv, local, local_library),
            "services: reward, frame streams over a WebSocket": lambda: DanceRewardVecEnv(venv, client, library, transport="websocket"),
            "services: reward, frame streams over HTTP": lambda: DanceRewardVecEnv(venv, client, library, transport="http"),
            "services: reward, frame pairs": lambda: DanceRewardVecEnv(venv, client, library, streams=False, transport="http"),
            "services: flow + reward": lambda: DanceRewardVecEnv(venv, client, library, flow_client=flow_client),
        }
        rows, alone = [], None
        try:
            if agent == "ur5":
                rows += ur5_reference_rows(config, library.episodes(), progress)
            for mode in MODES:
                progress(f"{agent}: {mode}")
                measured = steps_per_second(wrappers[mode](), config.timing)
                alone = alone or measured.rate
                rows.append([
                    agent, str(venv.num_envs), f"{config.frame_size}px", mode, fmt(measured.rate),
                    fmt(1e3 * venv.num_envs / measured.rate, 2), fmt(measured.rate / alone, 2), measured.describe(),
                ])
        finally:
            venv.close()
    return rows


def ur5_reference_rows(config: EnvStepsConfig, tracks: list[tuple[str, int]], progress: Callable[[str], None]) -> list[list[str]]:
    """Where a UR5e step's time goes: robosuite's step with no frame (physics, 8 substeps of
    0.002 s, and its Python controller), and the step with MuJoCo's photoreal frame."""
    rows = []
    venv = make_venv("ur5", config, tracks, {"renderer": "mujoco"})
    try:
        progress("ur5: MuJoCo renderer")
        measured = steps_per_second(venv, config.timing)
        rows.append(["ur5", str(venv.num_envs), f"{config.frame_size}px", "simulator, MuJoCo renderer (renderer=mujoco)",
                     fmt(measured.rate), fmt(1e3 * venv.num_envs / measured.rate, 2), "-", measured.describe()])
    finally:
        venv.close()
    from clients.rl.envs.ur5e import DancingUR5eEnv

    env = DancingUR5eEnv(frame_size=config.frame_size)
    try:
        env.reset(seed=0)
        stage, rng = env._stage, np.random.default_rng(0)
        low, high = stage.action_spec

        def window(seconds: float) -> float:
            import time

            steps, start = 0, time.perf_counter()
            while (elapsed := time.perf_counter() - start) < seconds:
                stage.step(rng.uniform(low, high))
                steps += 1
            return steps / elapsed

        progress("ur5: robosuite step, no frame")
        measured = windows_until_stable(window, config.timing)
        rows.append(["ur5", "1", "-", "robosuite step alone, no frame", fmt(measured.rate), fmt(1e3 / measured.rate, 2), "-", measured.describe()])
    finally:
        env.close()
    return rows


def run(config: EnvStepsConfig, out: Path | None, command: str) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    machine = machine_info()
    rows: list[list[str]] = []
    with tempfile.TemporaryDirectory(prefix="flowdance-bench-") as tmp:
        workdir = Path(tmp)
        model_dir = ensure_model(Path(config.model_dir) if config.model_dir else None, workdir)
        song = write_song(workdir, SONG_SECONDS)
        local = LocalRewardModel(model_dir)
        reference = reference_line(model_dir)
        with ServiceProcess("services.reward", {"model_dir": str(model_dir)}, workdir / "reward.log") as reward_url, \
                ServiceProcess("services.flow", {}, workdir / "flow.log") as flow_url, \
                tqdm(total=len(config.agents) * len(MODES) + 2 * ("ur5" in config.agents), desc="env steps", unit="row", file=sys.stderr) as bar:

            def progress(label: str) -> None:
                bar.set_postfix_str(label)
                bar.update()

            for agent in config.agents:
                rows += agent_rows(agent, config, (reward_url, flow_url), local, song, progress)
    text = "\n".join([
        report_header("Training env steps per second: reward path through the services vs in-process vs simulator alone", command, config, machine),
        reference,
        f"Random actions; every dancer draws its {config.frame_size}x{config.frame_size} frame inside `step` (part of the simulator "
        f"figure). VecEnv: {config.vec_env} (clients.rl.train: subproc by default, dummy in the cpu preset). Services: default settings, each its own process on "
        "loopback, protobuf. `vs alone`: steps/s divided by the simulator-alone steps/s. The UR5e draws its frames from its "
        "geom poses (renderer=silhouettes) unless the row says otherwise.\n",
        markdown_table(["agent", "envs", "frame", "mode", "env steps/s", "ms per vector step", "vs alone", "windows"], rows),
    ])
    write_report(text, out, config, machine, command)


def parse_args(argv: Sequence[str] | None) -> tuple[EnvStepsConfig, Path | None]:
    defaults = EnvStepsConfig()
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0] + ". Starts its own reward and flow services; the model "
                                     "is an untrained exported `small` model in a temp dir unless --model-dir is given.")
    parser.add_argument("--agents", type=lambda text: tuple(a for a in text.split(",") if a), default=defaults.agents,
                        help=f"comma-separated agents from {', '.join(AGENTS)} (default %(default)s; ur5 needs robosuite with EGL)")
    parser.add_argument("--cartpole-envs", type=int, default=defaults.cartpole_envs, help="CartPole envs in the VecEnv (default %(default)s)")
    parser.add_argument("--ur5-envs", type=int, default=defaults.ur5_envs, help="UR5e envs in the VecEnv (default %(default)s)")
    parser.add_argument("--vec-env", choices=("subproc", "dummy"), default=defaults.vec_env, help="one process per env, or all in this one (default %(default)s, as training)")
    parser.add_argument("--frame-size", type=int, default=defaults.frame_size, help="side of the dancers' frames, px (default %(default)s)")
    add_timing_flags(parser, defaults.timing)
    parser.add_argument("--model-dir", type=Path, help="exported model folder (default: export an untrained small model to a temp dir)")
    parser.add_argument("--quick", action="store_true", help="CI mode, under a minute: CartPole only, 2 envs in this process, 0.5 s windows (overrides those flags)")
    parser.add_argument("--out", type=Path, help="also write the markdown report here (and the config as <out>.json)")
    args = parser.parse_args(argv)
    unknown = [a for a in args.agents if a not in AGENTS]
    if unknown or not args.agents:
        parser.error(f"--agents must be taken from {', '.join(AGENTS)}, got {','.join(args.agents) or 'none'}")
    if min(args.cartpole_envs, args.ur5_envs) < 1 or args.frame_size < 16:
        parser.error("--cartpole-envs and --ur5-envs must be >= 1, --frame-size >= 16")
    timing = timing_from_args(parser, args)
    config = EnvStepsConfig(
        agents=args.agents, cartpole_envs=args.cartpole_envs, ur5_envs=args.ur5_envs, vec_env=args.vec_env, frame_size=args.frame_size,
        timing=timing,
        model_dir=str(args.model_dir) if args.model_dir else None, quick=args.quick,
    )
    if args.quick:
        config = replace(config, agents=("cartpole",), cartpole_envs=2, vec_env="dummy", timing=QUICK_TIMING)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
