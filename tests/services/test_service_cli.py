"""python -m services.reward / services.flow as a user runs them (subprocesses)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import httpx
import pytest

from services.flow.settings import FlowSettings
from services.reward.settings import RewardSettings


def run(module: str, *args: str, env: dict | None = None, timeout: float = 60):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})})


@pytest.mark.parametrize("module,settings_cls", [("services.reward", RewardSettings), ("services.flow", FlowSettings)])
def test_help_documents_every_setting_as_flag_and_env_var(module, settings_cls):
    result = run(module, "--help")
    assert result.returncode == 0
    for name in settings_cls.model_fields:
        assert f"--{name.replace('_', '-')}" in result.stdout
        assert f"FLOWDANCE_{name.upper()}" in result.stdout


def test_reward_service_without_a_model_exits_with_a_message_not_a_traceback(tmp_path):
    result = run("services.reward", "--model-dir", str(tmp_path / "none"))
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    assert f"no model at {tmp_path / 'none'}" in result.stderr and "python -m dance.reward.export" in result.stderr


def test_invalid_settings_from_env_or_flags_are_reported(tmp_path):
    from_env = run("services.flow", env={"FLOWDANCE_MAX_BATCH": "lots"})
    assert from_env.returncode == 2 and "invalid settings: max_batch" in from_env.stderr
    from_flag = run("services.flow", "--flow-options", "[1]")
    assert from_flag.returncode == 2 and "must be a JSON object" in from_flag.stderr
    queue = run("services.flow", "--max-batch", "64", "--queue-size", "8")
    assert queue.returncode == 2 and "queue_size (8) must be at least max_batch (64)" in queue.stderr


def test_flow_service_with_an_unknown_backend_exits_with_a_message():
    result = run("services.flow", "--flow-backend", "magic")
    assert result.returncode == 2 and "unknown flow backend 'magic'" in result.stderr and "Traceback" not in result.stderr


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_reward_service_starts_from_env_settings_and_becomes_ready(model_dir):
    port = free_port()
    env = {**os.environ, "FLOWDANCE_MODEL_DIR": str(model_dir), "FLOWDANCE_ORT_INTRA_OP_THREADS": "1"}
    process = subprocess.Popen([sys.executable, "-m", "services.reward", "--port", str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert process.poll() is None, process.stdout.read()
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "not ready within 60 s"
            time.sleep(0.2)
        assert "model small" in httpx.get(f"http://127.0.0.1:{port}/readyz").json()["detail"]
    finally:
        process.terminate()
        process.wait(30)
