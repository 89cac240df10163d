"""The shortened demo from a clean folder, through every stage, with real services and files."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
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
    for row in ("paper: Proposed w/ RM", "Dataset dancers", "**Proposed w/ RM**", "Random policy", "BPM-based control"):
        assert row in table, table
    metrics = json.loads((out / "dance" / "metrics.json").read_text())
    assert {"f1_16", "f1_32", "f1_64", "align"} <= set(metrics["beat"])
    for what in ("dance video", "beat plot", "metrics table"):
        assert what in log
    # Validation rounds dance songs that neither the corpus (reward model, dancer) nor the test split has.
    corpus_songs = {wav.name for wav in (out / "corpus" / "music").glob("*.wav")}
    rounds = [json.loads(line) for line in (out / "cartpole" / "validation.jsonl").read_text().splitlines()]
    assert rounds and all(len(r["songs"]) == 2 and not set(r["songs"]) & corpus_songs for r in rounds)
    # The stage trains with --extend-to, so its rounds are logged beside random dances of the songs.
    assert all(0 < r["random_beat_align"] <= 1 for r in rounds)
    # Every stage finished: a marker of what it ran, none of a stage still to continue.
    assert not list((out / ".stages").glob("*.started.json"))
    command = json.loads((out / ".stages" / "rl-train.json").read_text())["command"]
    assert command[command.index("--seed-retries") + 1] == "1"  # a try below its random dances gets one more seed


def test_no_service_left_running(demo_run):
    out, _, _ = demo_run
    services = json.loads((out / "logs" / "services.json").read_text())
    assert set(services) == {"services.flow", "services.reward"}
    _gone(services)


def test_second_run_reuses_work_and_ctrl_c_stops_services(demo_run):
    out, _, cwd = demo_run
    (out / ".stages" / "dance.json").unlink()  # only the last stage is left to redo
    proc = _demo(out, cwd)
    lines: list[str] = []
    dancing = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("[demo] dance:"):
                dancing.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if not dancing.wait(timeout=300):
        proc.kill()
        pytest.fail("the second run never reached the dance stage:\n" + "".join(lines)[-3000:])
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)  # Ctrl-C while a stage runs against the services
    proc.wait(timeout=120)
    reader.join(timeout=10)
    log = "".join(lines)
    for stage in ("corpus", "extract", "reward-train", "reward-export", "reward-evaluate", "validation-music", "rl-train", "rl-evaluate"):
        assert f"{stage}: done before, skipped" in log, log[-3000:]
    assert proc.returncode in (0, 130), log[-3000:]
    _gone(json.loads((out / "logs" / "services.json").read_text()))
