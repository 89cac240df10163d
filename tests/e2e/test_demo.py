"""The shortened demo from a clean folder, through every stage, with real services and files."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import imageio_ffmpeg
import pytest

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[2]


def _demo(out: Path, cwd: Path, **popen) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.Popen([sys.executable, "-m", "clients.demo", "--tiny", "--out", str(out)],
                            cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen)


def _streams(video: Path) -> str:
    # ffmpeg -i prints the stream list and exits non-zero because no output is given.
    probe = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(video)],
                           capture_output=True, text=True)
    return probe.stderr


def _gone(services: dict) -> None:
    for name, svc in services.items():
        with pytest.raises(ProcessLookupError):
            os.kill(svc["pid"], 0)
        port = int(svc["url"].rsplit(":", 1)[1])
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", port)) != 0, f"{name} still listening on {port}"


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("fresh")
    out = cwd / "demo-out"
    proc = _demo(out, cwd)
    log, _ = proc.communicate(timeout=1500)
    assert proc.returncode == 0, log[-4000:]
    return out, log, cwd


def test_every_artefact_is_written(demo_run):
    out, log, _ = demo_run
    streams = _streams(out / "dance" / "dance.mp4")
    assert re.search(r"Stream #\d+:\d+.*: Video:", streams), streams
    assert re.search(r"Stream #\d+:\d+.*: Audio:", streams), streams
    assert (out / "dance" / "speed.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "models" / "flow_encoder.onnx").stat().st_size > 0
    assert (out / "models" / "music_encoder.onnx").stat().st_size > 0
    report = (out / "reward-report" / "metrics.md").read_text()
    assert "AUC" in report or "auc" in report
    table = (out / "evaluation" / "table.md").read_text()
    for row in ("w/ RM", "random"):
        assert row in table, table
    metrics = json.loads((out / "dance" / "metrics.json").read_text())
    assert {"beat", "peak"} <= set(metrics) or "scores" in metrics
    for what in ("dance video", "beat plot", "metrics table"):
        assert what in log


def test_no_service_left_running(demo_run):
    out, _, _ = demo_run
    services = json.loads((out / "logs" / "services.json").read_text())
    assert set(services) == {"services.flow", "services.reward"}
    _gone(services)


def test_second_run_reuses_work_and_ctrl_c_stops_services(demo_run):
    out, _, cwd = demo_run
    (out / ".stages" / "dance.json").unlink()  # only the last stage is left to redo
    proc = _demo(out, cwd)
    deadline = time.monotonic() + 300
    services_file = out / "logs" / "services.json"
    while time.monotonic() < deadline:
        if services_file.exists() and len(json.loads(services_file.read_text() or "{}")) == 2:
            break
        time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail("the second run never started its services")
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    log, _ = proc.communicate(timeout=120)
    assert "corpus: done before, skipped" in log
    assert "rl-train: done before, skipped" in log
    assert proc.returncode in (0, 130), log[-3000:]
    _gone(json.loads(services_file.read_text()))
