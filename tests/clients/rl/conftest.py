"""Real services for the RL client tests: an untrained `small` reward model exported to ONNX, the
reward and flow services started as subprocesses on free loopback ports (always stopped), and
short synthetic songs written as wav files; a headless browser and a loopback file server for the
pages the clients write."""

from __future__ import annotations

import functools
import http.server
import os
import shutil
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from dance.data.synth_music import synth_track
from flowdance_client import FlowClient, RewardClient, ServiceUnavailable

REPO = Path(__file__).resolve().parents[3]
SONGS = (("mBR0", 80.0, "BR"), ("mPO1", 90.0, "PO"))  # at their AIST tempo priors
SONG_SECONDS = 6.0


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _service_env(cache: Path, **settings: str) -> dict[str, str]:
    env = dict(os.environ, FLOWDANCE_CACHE_DIR=str(cache), OMP_NUM_THREADS="1")
    env.update({f"FLOWDANCE_{key.upper()}": value for key, value in settings.items()})
    return env


def _start(module: str, port: int, env: dict[str, str], client) -> subprocess.Popen:
    log = open(Path(env["FLOWDANCE_CACHE_DIR"]) / f"{module}.log", "wb")
    process = subprocess.Popen([sys.executable, "-m", module, "--port", str(port)], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        client.wait_ready(timeout=120)
    except ServiceUnavailable:
        _stop(process)
        log.close()
        raise RuntimeError(f"{module} did not get ready; its log: {(Path(env['FLOWDANCE_CACHE_DIR']) / f'{module}.log').read_text()[-3000:]}")
    return process


def _stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


@pytest.fixture
def unused_port() -> int:
    """A loopback port nothing listens on."""
    return free_port()


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("model")
    subprocess.run(
        [sys.executable, "-m", "dance.reward.export", "--config", "small", "--untrained", "--out", str(out)],
        cwd=REPO, check=True, capture_output=True,
    )
    return out


@pytest.fixture(scope="session")
def music_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("music")
    for name, bpm, genre in SONGS:
        synth_track(folder / f"{name}.wav", bpm, genre, SONG_SECONDS, seed=1)
    (folder / "notes.txt").write_text("not audio: the library must skip this\n")
    return folder


@pytest.fixture(scope="session")
def reward_url(model_dir, tmp_path_factory) -> Iterator[str]:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = _service_env(tmp_path_factory.mktemp("reward-cache"), model_dir=str(model_dir), ort_intra_op_threads="1")
    with RewardClient(url) as client:
        process = _start("services.reward", port, env, client)
    yield url
    _stop(process)


@pytest.fixture(scope="session")
def flow_url(tmp_path_factory) -> Iterator[str]:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with FlowClient(url) as client:
        process = _start("services.flow", port, _service_env(tmp_path_factory.mktemp("flow-cache")), client)
    yield url
    _stop(process)


@pytest.fixture
def reward_client(reward_url) -> Iterator[RewardClient]:
    with RewardClient(reward_url) as client:
        yield client


# Headless Chromium on a machine without a network: without these it waits on the network
# (QUIC, component updates, sync) and can hang.
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]


@pytest.fixture
def chromium():
    """A headless Chromium (the system's, driven by Playwright; `make browser` installs Debian's), or a
    skip that says what is missing. Playwright gives it a fresh profile of its own. One per test:
    while Playwright's sync API is open, an event loop counts as running in the main thread, and
    any other test that calls asyncio.run (or Ray Serve's sync handles) meanwhile would fail."""
    try:
        from playwright.sync_api import Error, sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]')")
    executable = os.environ.get("FLOWDANCE_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if executable is None:
        pytest.skip("no chromium on PATH (make browser installs Debian's; or set FLOWDANCE_CHROMIUM)")
    with sync_playwright() as playwright:
        try:
            browser = playwright.chromium.launch(executable_path=executable, headless=True, args=CHROMIUM_FLAGS, timeout=60_000)
        except Error as exc:
            pytest.skip(f"{executable} did not start: {str(exc)[:500]}")
        yield browser
        browser.close()


@pytest.fixture
def serve_folder():
    """``serve_folder(path)`` → the loopback URL of an HTTP server for that folder (stopped after the test)."""
    servers = []

    class QuietHandler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, format, *args):  # noqa: A002 - the base class's name
            pass

    def serve(folder: Path) -> str:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(QuietHandler, directory=str(folder)))
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return f"http://127.0.0.1:{server.server_port}"

    yield serve
    for server in servers:
        server.shutdown()
        server.server_close()
