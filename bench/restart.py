"""A CartPole training run through the services rides out kill -9 and restart of each of them.

    python -m bench.restart --steps 20000 --out bench/results/restart.md
    python -m bench.restart --quick

Starts the flow service and the reward service (frames go through the reward service to the flow
service, as `FLOWDANCE_FLOW_URL` sets up), then `python -m clients.rl.train cartpole` against them.
While it trains: kill -9 of the flow service, restarted after `--down-s`; later kill -9 of the
reward service (without a track store, so the client must register its tracks again), restarted
at once. Reports the trainer's exit status, the steps its saved model holds against those asked
for, and how long each outage stalled the run.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import httpx

from bench.common import REPO, BenchError, bench_main, ensure_model, free_port, machine_info, markdown_table, report_header, write_report, write_song

PROG = "python -m bench.restart"
READY_S = 180.0


@dataclass(frozen=True)
class RestartConfig:
    steps: int = 20000
    n_envs: int = 4
    kill_flow_at_s: float = 20.0
    kill_reward_at_s: float = 45.0
    down_s: float = 3.0
    model_dir: str | None = None


class Service:
    """A service process on a fixed port that can be killed and started again."""

    def __init__(self, module: str, env: dict[str, str], log: Path) -> None:
        self.module, self.env, self.log = module, env, log
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None

    def start(self) -> float:
        """Starts it; returns the seconds until /readyz said 200."""
        started = time.monotonic()
        with open(self.log, "ab") as log:
            self.process = subprocess.Popen([sys.executable, "-m", self.module, "--port", str(self.port)], cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        while time.monotonic() - started < READY_S:
            if self.process.poll() is not None:
                raise BenchError(f"{self.module} exited with {self.process.returncode}; see {self.log}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return time.monotonic() - started
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise BenchError(f"{self.module} was not ready after {READY_S:g} s")

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait()


def saved_steps(run_dir: Path) -> int | None:
    """num_timesteps of the run's saved model.zip (SB3 keeps it in the zip's JSON ``data``)."""
    import json

    path = run_dir / "model.zip"
    if not path.is_file():
        return None
    with zipfile.ZipFile(path) as archive:
        return int(json.loads(archive.read("data"))["num_timesteps"])


def run(config: RestartConfig, out: Path | None, command: str) -> None:
    machine = machine_info()
    with tempfile.TemporaryDirectory(prefix="flowdance-restart-") as work:
        folder = Path(work)
        model = ensure_model(Path(config.model_dir) if config.model_dir else None, folder)
        music = folder / "music"
        music.mkdir()
        write_song(music)
        env = dict(os.environ, OMP_NUM_THREADS="1", FLOWDANCE_CACHE_DIR=str(folder / "cache"), FLOWDANCE_LOG_LEVEL="warning")
        flow = Service("services.flow", env, folder / "flow.log")
        reward = Service("services.reward", dict(env, FLOWDANCE_MODEL_DIR=str(model), FLOWDANCE_FLOW_URL=flow.url, FLOWDANCE_ORT_INTRA_OP_THREADS="1"), folder / "reward.log")
        events = []
        try:
            flow.start()
            reward.start()
            run_dir = folder / "run"
            train = subprocess.Popen(
                [sys.executable, "-m", "clients.rl.train", "cartpole", "--music", str(music), "--reward-url", reward.url, "--out", str(run_dir),
                 "--total-steps", str(config.steps), "--n-envs", str(config.n_envs), "--vec-env", "dummy", "--checkpoint-every", str(10**9), "--seed", "0"],
                cwd=REPO, env=env, stdout=open(folder / "train.log", "wb"), stderr=subprocess.STDOUT,
            )
            started = time.monotonic()
            plan = [(config.kill_flow_at_s, flow, config.down_s), (config.kill_reward_at_s, reward, 0.0)]
            for at, service, down in plan:
                while time.monotonic() - started < at and train.poll() is None:
                    time.sleep(0.1)
                if train.poll() is not None:
                    raise BenchError(f"training ended (status {train.returncode}) before the kill of {service.module} at {at:g} s: use more --steps; its log:\n{(folder / 'train.log').read_text()[-2000:]}")
                killed = time.monotonic() - started
                service.kill()
                time.sleep(down)
                ready = service.start()
                events.append((service.module, f"{killed:.1f}", f"{down + ready:.1f}"))
            code = train.wait(timeout=3600)
            wall = time.monotonic() - started
        finally:
            reward.kill()
            flow.kill()
        steps = saved_steps(run_dir)
        lines = (folder / "train.log").read_text(errors="replace").replace("\r", "\n").splitlines()
        # The temp folder's name is this machine's, not the report's.
        log_tail = "\n".join([line for line in lines if line.strip()][-3:]).replace(str(folder), "<temp folder>")
    rows = [(module, at, down) for module, at, down in events]
    summary = markdown_table(["trainer exit status", "steps asked", "steps in model.zip", "wall s"], [(code, config.steps, steps, f"{wall:.0f}")])
    text = "\n".join([
        report_header("Training through a kill -9 and restart of each service", command, config, machine),
        "### Outages\n", markdown_table(["service killed (kill -9)", "at s", "down s (until ready again)"], rows),
        "### Result\n", summary,
        "### End of the trainer's log\n", "```\n" + log_tail + "\n```\n",
    ])
    write_report(text, out, config, machine, command)
    if code != 0 or steps is None or steps < config.steps:
        raise BenchError(f"the training run did not survive: exit status {code}, {steps} of {config.steps} steps")


def parse_args(argv: Sequence[str] | None) -> tuple[RestartConfig, Path | None]:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=RestartConfig.steps, help="training steps (default %(default)s)")
    parser.add_argument("--n-envs", type=int, default=RestartConfig.n_envs, help="CartPole envs per step (default %(default)s)")
    parser.add_argument("--kill-flow-at-s", type=float, default=RestartConfig.kill_flow_at_s, help="seconds into training of the flow service's kill -9 (default %(default)s)")
    parser.add_argument("--kill-reward-at-s", type=float, default=RestartConfig.kill_reward_at_s, help="seconds into training of the reward service's kill -9 (default %(default)s)")
    parser.add_argument("--down-s", type=float, default=RestartConfig.down_s, help="seconds the flow service stays down (default %(default)s)")
    parser.add_argument("--model-dir", help="exported model (default: an untrained small export in a temp dir)")
    parser.add_argument("--quick", action="store_true", help="6000 steps, kills at 8 s and 16 s")
    parser.add_argument("--out", type=Path, help="also write the report here (and its config as .json)")
    args = parser.parse_args(argv)
    config = RestartConfig(args.steps, args.n_envs, args.kill_flow_at_s, args.kill_reward_at_s, args.down_s, args.model_dir)
    if args.quick:
        config = RestartConfig(6000, args.n_envs, 8.0, 16.0, args.down_s, args.model_dir)
    return config, args.out


def main(argv: Sequence[str] | None = None) -> int:
    return bench_main(PROG, parse_args, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
