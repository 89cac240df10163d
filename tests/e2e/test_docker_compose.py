"""`docker compose up` for real: both images built, the stack up, the healthchecks healthy, the
reward service answering through its published port, and `docker compose down` leaving nothing.

`make test-docker` runs this after docker/e2e/prepare.sh (a Docker daemon, a compose, and a local
stand-in for the public python:3.11-slim base image, for machines that reach no image registry;
the Dockerfiles keep the public image, only this test passes the local one as BASE_IMAGE). Where
that could not be had, the test skips with prepare.sh's reason. The build installs the services'
packages from the package index inside the build, as users' builds do; the first build takes
several minutes (PyPI's torch wheels), later ones reuse Docker's layer cache.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from dance.data.synth_music import synth_track
from flowdance_client import FlowClient, RewardClient

pytestmark = [pytest.mark.slow, pytest.mark.docker, pytest.mark.timeout(3600)]

ROOT = Path(__file__).resolve().parents[2]
STATE = Path(os.environ.get("FLOWDANCE_E2E_STATE", "/tmp/flowdance-docker-e2e"))
BASE_IMAGE = os.environ.get("FLOWDANCE_E2E_BASE_IMAGE", "flowdance-e2e/python:3.11-bookworm")
PROJECT = "flowdance-e2e"
PORTS = {"reward": 8000, "flow": 8001}
API_KEY = "e2e-secret"
BUILD_TIMEOUT = 3000
HEALTHY_TIMEOUT = 600


def run(command: list[str], cwd: Path | None = None, timeout: float = 120, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def compose_command() -> list[str] | None:
    """``docker compose`` (the v2 plugin) where there is one, else Debian's ``docker-compose`` (v1)."""
    if run(["docker", "compose", "version"]).returncode == 0:
        return ["docker", "compose"]
    return ["docker-compose"] if shutil.which("docker-compose") else None


def port_in_use(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def unavailable_reason() -> str:
    note = STATE / "unavailable"
    return note.read_text().strip() if note.is_file() else "run docker/e2e/prepare.sh first (make test-docker does)"


@pytest.fixture(scope="module")
def compose() -> list[str]:
    """The compose command, or a skip saying what this machine lacks."""
    if shutil.which("docker") is None:
        pytest.skip(f"no docker CLI; {unavailable_reason()}")
    info = run(["docker", "info"], timeout=30)
    if info.returncode != 0:
        pytest.skip(f"no Docker daemon answers ({info.stderr.strip()[-300:]}); {unavailable_reason()}")
    command = compose_command()
    if command is None:
        pytest.skip(f"neither `docker compose` nor docker-compose; {unavailable_reason()}")
    if run(["docker", "image", "inspect", BASE_IMAGE]).returncode != 0:
        pytest.skip(f"no local base image {BASE_IMAGE}; {unavailable_reason()}")
    busy = [port for port in PORTS.values() if port_in_use(port)]
    if busy:
        pytest.skip(f"127.0.0.1 ports {busy} are taken: compose publishes the services there")
    return command


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    """The repository's files as a fresh clone has them (tracked and not ignored), plus an override
    that builds on the local base image."""
    out = tmp_path_factory.mktemp("compose-project")
    listed = run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT)
    assert listed.returncode == 0, listed.stderr
    for name in filter(None, listed.stdout.split("\0")):
        source = ROOT / name
        if source.is_file():  # a file deleted in the work tree but not yet in git is listed too
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, out / name)
    base = {"build": {"args": {"BASE_IMAGE": BASE_IMAGE}}}
    (out / "docker-compose.e2e.yml").write_text(json.dumps({"services": {name: base for name in PORTS}}))
    return out


def containers(label_filter: str) -> list[str]:
    listed = run(["docker", "ps", "-aq", "--filter", label_filter])
    assert listed.returncode == 0, listed.stderr
    return listed.stdout.split()


def wait_healthy(compose: list[str], project: Path, env: dict[str, str]) -> dict[str, str]:
    """Service name → container id once both healthchecks pass; fails with the logs if one
    turns unhealthy, exits, or is not healthy in `HEALTHY_TIMEOUT` seconds."""
    deadline = time.monotonic() + HEALTHY_TIMEOUT
    states: dict[str, dict] = {}
    while time.monotonic() < deadline:
        ids = {name: run([*compose, "ps", "-q", name], cwd=project, env=env).stdout.strip() for name in PORTS}
        states = {name: json.loads(run(["docker", "inspect", "--format", "{{json .State}}", cid]).stdout) for name, cid in ids.items() if cid}
        health = {name: state.get("Health", {}).get("Status") for name, state in states.items()}
        broken = [name for name, state in states.items() if state["Status"] == "exited" or health[name] == "unhealthy"]
        if broken:
            logs = run([*compose, "logs", "--no-color", *broken], cwd=project, env=env).stdout[-4000:]
            pytest.fail(f"{broken} did not stay up: {health}\n{logs}")
        if len(health) == len(PORTS) and set(health.values()) == {"healthy"}:
            return ids
        time.sleep(5)
    logs = run([*compose, "logs", "--no-color"], cwd=project, env=env).stdout[-4000:]
    pytest.fail(f"not healthy within {HEALTHY_TIMEOUT} s: { {n: s.get('Health', {}).get('Status') for n, s in states.items()} }\n{logs}")


def test_compose_up_builds_both_images_serves_rewards_through_the_published_port_and_down_leaves_nothing(compose, project, tmp_path):
    env = {**os.environ, "FLOWDANCE_API_KEY": API_KEY}
    files = ["-p", PROJECT, "-f", "docker-compose.yml", "-f", "docker-compose.e2e.yml"]
    label = f"label=com.docker.compose.project={PROJECT}"
    # What an aborted earlier run may have left (containers, the models volume).
    run([*compose, *files, "down", "-v", "--remove-orphans"], cwd=project, env=env, timeout=300)
    try:
        up = run([*compose, *files, "up", "-d", "--build"], cwd=project, env=env, timeout=BUILD_TIMEOUT)
        assert up.returncode == 0, f"docker compose up failed:\n{up.stdout[-3000:]}\n{up.stderr[-3000:]}"
        wait_healthy([*compose, *files], project, env)

        reward_url, flow_url = (f"http://127.0.0.1:{PORTS[name]}" for name in ("reward", "flow"))
        # Auth is on (FLOWDANCE_API_KEY reached both containers, and their healthchecks send it).
        assert httpx.get(f"{reward_url}/model", timeout=10).status_code == 401
        synth_track(tmp_path / "mBR0.wav", 80.0, "BR", 4.0, seed=1)
        rng = np.random.default_rng(0)
        frames = rng.integers(0, 255, size=(3, 2, 32, 32, 3), dtype=np.uint8)
        # A long timeout: the first song a fresh container analyses took over the default 30 s here (librosa
        # JIT-compiles its numba kernels on first use; 2 busy cores).
        with RewardClient(reward_url, api_key=API_KEY, timeout=300) as client:
            info = client.model_info()
            assert info.config_name == "small"  # the entrypoint's untrained export into the empty volume
            track = client.register_track(tmp_path / "mBR0.wav")
            # Frames, not flows: the reward service gets their flow from the flow container by name.
            result = client.reward(frames=frames, track_ids=[track.track_id] * 3, track_frames=[10, 20, 30])
        assert result.similarity.shape == (3,) and np.all(np.abs(result.similarity) <= 1.0 + 1e-5)
        with FlowClient(flow_url, api_key=API_KEY) as flow_client:
            flow = flow_client.flow(frames[:, 0], frames[:, 1])
        assert flow.shape == (3, 2, 32, 32)

        down = run([*compose, *files, "down", "-v"], cwd=project, env=env, timeout=300)
        assert down.returncode == 0, down.stderr
        assert containers(label) == []
        for kind in ("network", "volume"):
            left = run(["docker", kind, "ls", "-q", "--filter", label])
            assert left.returncode == 0 and left.stdout.split() == [], f"{kind}s left: {left.stdout}"
        assert not any(port_in_use(port) for port in PORTS.values())
    finally:
        if containers(label):
            run([*compose, *files, "down", "-v", "--remove-orphans"], cwd=project, env=env, timeout=300)
