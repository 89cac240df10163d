"""The whole flowdance pipeline on a fresh machine, CPU only: ``python -m clients.demo`` (``make demo``).

Stages, each a command a user could run by hand (they are printed as they run):

1. ``dance.data.synth``      synthetic dance corpus in the AIST layout
2. ``dance.data.extract``    DIS optical flow + music features into a store
3. ``dance.reward.train``    the ``small`` reward model
4. ``dance.reward.export``   ONNX encoders into ``models/``
5. ``dance.reward.evaluate`` retrieval / timing report on held-out songs
6. ``dance.data.synth``      5 held-out songs (music ids the corpus does not have) for validation
7. ``clients.rl.train``      a CartPole dancer, the reward model in-process (``--reward-model``),
                            keeping the checkpoint that dances best to the held-out songs
8. services                 ``services.flow`` and ``services.reward`` on loopback
9. ``clients.rl.evaluate``   beat metrics on the store's test songs against a random policy (through the services)
10. ``clients.rl.dance``     a dance video (with sound) + beat plot for a test song (through the services)

A stage that finished is skipped on the next run as long as its command and the code it runs are
unchanged (`code_version`), so a second ``make demo`` only redoes what changed. The services it
starts are stopped at the end, on failure and on Ctrl-C.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import httpx


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of every stage; the time the defaults take is in README, "What `make demo` does"."""

    out: Path = Path("demo-out")
    songs: int = 24
    dancers: int = 2
    seconds: float = 20.0
    video_size: int = 128
    reward_steps: int = 2000
    reward_batch: int = 128
    # PPO with the paper's batch (8 envs x 2048 steps per rollout, batches of 2048). A run's dance
    # swings from one update to the next (held-out F1@1/16 0.437, 0.430, 0.318 at 150k, 250k and
    # 400k of one run; 0.355 after the update at 262k), so the demo keeps the checkpoint that danced
    # best (validation every rl_validate_every steps) on validate_songs songs that are neither in the
    # corpus nor among the test songs evaluate scores: its 200k checkpoint, F1@1/16 0.448 against the
    # random policy's 0.351 (README). 1.25M steps danced better still (0.474) at 5x the time.
    rl_steps: int = 250_000
    # Past rl_steps, a validation round at a time, while no round dances better than random dances
    # of the same songs: whether 250k steps get there depends on the PPO seed and even on the reward
    # model's float sums (README, "What `make demo` does").
    rl_extend_to: int = 500_000
    # And when rl_extend_to does not get there either, a fresh PPO seed is an independent try (one
    # rescued the reward model whose seed 0 fell below random dances by 508k steps).
    rl_seed_retries: int = 1
    rl_validate_every: int = 50_000
    validate_songs: int = 5
    validate_seconds: float = 20.0
    rl_envs: int = 8
    rl_n_steps: int = 2048
    rl_batch: int = 2048
    frame_size: int = 64
    eval_seconds: float = 20.0
    seed: int = 0

    @classmethod
    def tiny(cls, out: Path) -> "DemoConfig":
        """Smallest sizes that still run every stage: for the end-to-end test."""
        return cls(out=out, songs=3, dancers=1, seconds=4.0, video_size=64, reward_steps=20,
                   reward_batch=16, rl_steps=256, rl_extend_to=512, rl_envs=2, rl_n_steps=64, rl_batch=64,
                   frame_size=32, eval_seconds=3.0, rl_validate_every=128, validate_songs=2, validate_seconds=2.0)


class DemoError(RuntimeError):
    """A stage failed; the message says which and how to see why."""


REPO = Path(__file__).resolve().parents[1]
# The packages whose code a stage's output depends on, by the stage module's top package: the
# core alone for dance.* (so a client change does not retrain the reward model), everything a
# client reaches for clients.*.
STAGE_CODE = {"dance": ("dance",), "clients": ("dance", "clients", "flowdance_client", "services")}


def code_version(module: str, root: Path = REPO) -> str:
    """sha256 of the Python sources (paths and bytes) of the packages stage ``module`` depends on."""
    digest = hashlib.sha256()
    for package in STAGE_CODE[module.split(".")[0]]:
        for source in sorted((root / package).rglob("*.py")):
            digest.update(source.relative_to(root).as_posix().encode() + b"\0" + source.read_bytes() + b"\0")
    return digest.hexdigest()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Pipeline:
    def __init__(self, config: DemoConfig):
        self.config = config
        self.out = config.out.resolve()
        self.stages_dir = self.out / ".stages"
        self.logs = self.out / "logs"
        self.services: list[subprocess.Popen] = []
        self.services_file = self.logs / "services.json"

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    def stage(self, name: str, args: list[str], outputs: list[Path], service_args: tuple[str, ...] = ()) -> None:
        """Run ``python -m <args> <service_args>`` unless ``args`` already finished and left its outputs.

        ``service_args`` (service URLs, whose ports change from run to run) are not part of what is compared.
        """
        command = [sys.executable, "-m", *args, *service_args]
        marker = self.stages_dir / f"{name}.json"
        if self.done(name, args, outputs):
            print(f"[demo] {name}: done before, skipped", flush=True)
            return
        print(f"[demo] {name}: {shlex.join(['python', '-m', *args, *service_args])}", flush=True)
        started, code = time.monotonic(), code_version(args[0])  # the code that runs, not what it is when done
        # What was started, so that a run stopped part-way is continued only by the same command and code.
        self._started_marker(name).write_text(json.dumps({"command": args, "code": code}))
        # Progress bars go straight to the terminal; the exit code decides.
        result = subprocess.run(command)
        if result.returncode != 0:
            raise DemoError(f"stage '{name}' failed (exit {result.returncode}); its output is above. "
                            f"Fix the cause and run `make demo` again: finished stages are kept.")
        missing = [str(p) for p in outputs if not p.exists()]
        if missing:
            raise DemoError(f"stage '{name}' finished but did not write {', '.join(missing)}")
        marker.write_text(json.dumps({"command": args, "code": code, "seconds": round(time.monotonic() - started, 1)}))
        self._started_marker(name).unlink()  # finished: nothing left to continue

    def done(self, name: str, args: list[str], outputs: list[Path]) -> bool:
        """Whether stage ``name`` already ran ``args`` with today's code and its outputs are still there."""
        marker = self.stages_dir / f"{name}.json"
        if not (marker.exists() and all(p.exists() for p in outputs)):
            return False
        ran = json.loads(marker.read_text())
        return ran.get("command") == args and ran.get("code") == code_version(args[0])

    def _started_marker(self, name: str) -> Path:
        return self.stages_dir / f"{name}.started.json"

    def continue_training(self, name: str, args: list[str], run: Path) -> tuple[str, ...]:
        """Extra arguments for training stage ``name`` into ``run``: train refuses to start over an
        earlier run, so one that the same command and code started and stopped part-way continues
        from its checkpoint (``--resume``); any other (no checkpoint, other arguments, other code,
        or finished by other code: its policy is not what today's code would train) is removed to
        start afresh. A finished stage is left alone."""
        if self.done(name, args, [run / "model.zip"]):
            return ()
        marker = self._started_marker(name)
        started = json.loads(marker.read_text()) if marker.exists() else {}
        same = started.get("command") == args and started.get("code") == code_version(args[0])
        # Imported here, as BEST_MODEL below: the module brings torch and SB3.
        from clients.rl.train import BELOW_CHANCE

        # A --seed-retries try may have set earlier tries aside before its own first checkpoint.
        if same and (any((run / "checkpoints").glob("model_*_steps.zip")) or (run / BELOW_CHANCE).is_dir()):
            return ("--resume",)
        if run.exists():
            shutil.rmtree(run)
        return ()

    def start_service(self, module: str, port: int, env: dict[str, str]) -> str:
        url = f"http://127.0.0.1:{port}"
        log = open(self.logs / f"{module.split('.')[-1]}.log", "w")
        print(f"[demo] starting {module} on {url} (log: {log.name})", flush=True)
        proc = subprocess.Popen([sys.executable, "-m", module, "--host", "127.0.0.1", "--port", str(port)],
                                env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        self.services.append(proc)
        # Written for the operator (and the e2e test) to see what was started and check it is gone.
        started = json.loads(self.services_file.read_text()) if self.services_file.exists() else {}
        started[module] = {"pid": proc.pid, "url": url}
        self.services_file.write_text(json.dumps(started, indent=2))
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise DemoError(f"{module} exited with {proc.returncode} at start; see {log.name}")
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    return url
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise DemoError(f"{module} was not ready after 180 s; see {log.name}")

    def stop_services(self) -> None:
        for proc in self.services:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.services:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        self.services.clear()

    def held_out_song(self) -> Path:
        manifest = json.loads(self.path("store", "manifest.json").read_text())
        test_ids = sorted(mid for mid, m in manifest["music"].items() if m.get("split") == "test")
        if not test_ids:
            raise DemoError("the store has no held-out (test) songs; use more --songs")
        return self.path("corpus", "music", f"{test_ids[0]}.wav")

    def run(self) -> dict[str, Path]:
        c = self.config
        for d in (self.out, self.stages_dir, self.logs):
            d.mkdir(parents=True, exist_ok=True)
        self.services_file.unlink(missing_ok=True)
        (self.out / "demo_config.json").write_text(json.dumps({k: str(v) for k, v in asdict(c).items()}, indent=2))

        corpus, store, reward_run, models = (self.path(n) for n in ("corpus", "store", "reward", "models"))
        self.stage("corpus", ["dance.data.synth", "--out", str(corpus), "--songs", str(c.songs),
                              "--dancers", str(c.dancers), "--seconds", str(c.seconds),
                              "--size", str(c.video_size), "--seed", str(c.seed)],
                   [corpus / "videos", corpus / "music"])
        self.stage("extract", ["dance.data.extract", "--corpus", str(corpus), "--out", str(store)],
                   [store / "manifest.json"])
        self.stage("reward-train", ["dance.reward.train", "--data", str(store), "--config", "small",
                                    "--out", str(reward_run), "--steps", str(c.reward_steps),
                                    "--batch-size", str(c.reward_batch), "--seed", str(c.seed),
                                    # Two torch threads whose OpenMP waits are passive (see `dance`):
                                    # 0.6-0.95x one thread's time on 2 idle cores, and no slower than
                                    # one beside other work, where spinning ones took twice as long.
                                    "--threads", "2"],
                   [reward_run / "last.pt"])
        self.stage("reward-export", ["dance.reward.export", "--checkpoint", str(reward_run / "last.pt"),
                                     "--out", str(models)],
                   [models / "flow_encoder.onnx", models / "music_encoder.onnx"])
        self.stage("reward-evaluate", ["dance.reward.evaluate", "--data", str(store), "--model-dir", str(models),
                                       "--out", str(self.path("reward-report"))],
                   [self.path("reward-report", "metrics.md")])

        validation_music = self.path("validation-music")
        self.stage("validation-music", ["dance.data.synth", "--out", str(validation_music), "--songs", str(c.songs),
                                        "--seconds", str(c.seconds), "--seed", str(c.seed),
                                        "--held-out-songs", str(c.validate_songs)],
                   [validation_music / "held_out_config.json"])

        dancer = self.path("cartpole")
        # The reward model in this process (--reward-model): on 2 CPU cores PPO steps ~10x faster
        # than through the services, and CartPole needs about a million steps to dance.
        train_args = ["clients.rl.train", "cartpole", "--store", str(store), "--music", str(corpus / "music"),
                      "--reward-model", str(models), "--vec-env", "dummy", "--torch-threads", "1",
                      "--out", str(dancer),
                      "--n-envs", str(c.rl_envs), "--total-steps", str(c.rl_steps),
                      "--ppo-n-steps", str(c.rl_n_steps), "--batch-size", str(c.rl_batch),
                      "--frame-size", str(c.frame_size), "--seed", str(c.seed),
                      # A --rl-steps past rl_extend_to leaves nothing to extend.
                      "--extend-to", str(max(c.rl_extend_to, c.rl_steps) if c.rl_extend_to else 0),
                      "--seed-retries", str(c.rl_seed_retries if c.rl_extend_to else 0),
                      "--validate-every", str(c.rl_validate_every), "--validate-seconds", str(c.validate_seconds),
                      "--validate-music", str(validation_music), "--validate-songs", str(c.validate_songs)]
        self.stage("rl-train", train_args, [dancer / "model.zip"], self.continue_training("rl-train", train_args, dancer))
        # Imported here: the module brings torch and SB3, which the rest of this driver never needs.
        from clients.rl.validation import BEST_MODEL

        # No best_model.zip when no validation round kept the penalty within its limit.
        policy = next(p for p in (dancer / BEST_MODEL, dancer / "model.zip") if p.is_file())
        flow_url = self.start_service("services.flow", _free_port(), {})
        reward_url = self.start_service("services.reward", _free_port(),
                                        {"FLOWDANCE_MODEL_DIR": str(models), "FLOWDANCE_FLOW_URL": flow_url})
        self.stage("rl-evaluate", ["clients.rl.evaluate", "--agent", "cartpole", "--policy", f"rm={policy}",
                                   "--data", str(store), "--max-seconds", str(c.eval_seconds),
                                   "--out", str(self.path("evaluation"))],
                   [self.path("evaluation", "table.md")], ("--reward-url", reward_url, "--flow-url", flow_url))
        song = self.held_out_song()
        self.stage("dance", ["clients.rl.dance", "--policy", str(policy), "--audio", str(song),
                             "--out", str(self.path("dance"))],
                   [self.path("dance", "dance.mp4"), self.path("dance", "speed.png")], ("--reward-url", reward_url))
        self.stop_services()
        return {
            "dance video (with sound)": self.path("dance", "dance.mp4"),
            "beat plot": self.path("dance", "speed.png"),
            "dance metrics": self.path("dance", "metrics.json"),
            "reward-model report": self.path("reward-report", "metrics.md"),
            "metrics table": self.path("evaluation", "table.md"),
            "ONNX models": models,
        }


# The sizes a user may change from the command line, and what each sizes.
OVERRIDES = {
    "songs": "songs of the synthetic corpus the reward model learns from",
    "dancers": "dancers per song in that corpus",
    "seconds": "length of each corpus song in seconds",
    "reward_steps": "training steps of the reward model",
    "rl_steps": "env steps the CartPole dancer trains for",
    "rl_extend_to": "env steps it may train for in all (if more than --rl-steps) while no validation round beats random dances; 0 stops at --rl-steps",
    "rl_seed_retries": "fresh PPO seeds tried when a run still dances no better than random dances at --rl-extend-to (each a whole run more); 0 for none",
    "rl_envs": "CartPole envs stepped side by side",
    "seed": "seed of the corpus, the held-out songs, the reward model and the dancer",
}

ZERO_ALLOWED = ("rl_extend_to", "rl_seed_retries")
"""Overrides for which 0 turns a stage's option off rather than sizing it to nothing."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m clients.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DemoConfig.out, help="folder everything is written to (default: %(default)s)")
    parser.add_argument("--tiny", action="store_true", help="smallest sizes that exercise every stage (a smoke test)")
    tiny = DemoConfig.tiny(Path())
    for field, what in OVERRIDES.items():
        default = getattr(DemoConfig, field)
        # default=None, so that only what was given overrides --tiny's sizes; the help says the full run's.
        parser.add_argument(f"--{field.replace('_', '-')}", type=type(default), default=None, help=f"{what} (default: {default}; --tiny: {getattr(tiny, field)})")
    args = parser.parse_args(argv)
    config = DemoConfig.tiny(args.out) if args.tiny else DemoConfig(out=args.out)
    overrides = {f: getattr(args, f) for f in OVERRIDES if getattr(args, f) is not None}
    for field in ZERO_ALLOWED:
        if overrides.get(field, 0) < 0:
            parser.error(f"--{field.replace('_', '-')} must be 0 or more")
    small = [f"--{f.replace('_', '-')} {v:g}" for f, v in overrides.items() if f not in ("seed", *ZERO_ALLOWED) and not v > 0]
    if small:
        parser.error(f"{', '.join(small)}: sizes must be above 0")
    config = DemoConfig(**{**asdict(config), **overrides})

    pipeline = Pipeline(config)
    # SIGTERM (e.g. from CI or `kill`) takes the same clean-up path as Ctrl-C.
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    started = time.monotonic()
    try:
        artefacts = pipeline.run()
    except DemoError as exc:
        print(f"[demo] error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("[demo] interrupted; services stopped. Run again to continue where it stopped.", file=sys.stderr)
        return 130
    finally:
        pipeline.stop_services()
    print(f"\n[demo] finished in {(time.monotonic() - started) / 60:.1f} min. Results:")
    for what, where in artefacts.items():
        print(f"  {what:26s} {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
