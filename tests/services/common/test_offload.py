"""The JSON worker process of services.common.offload, with a real service process: it decodes a
large JSON body, and it does not outlive a service killed with SIGKILL."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from flowdance_client import RewardClient, codec
from flowdance_client.proto import reward_pb2
from services.common.offload import INLINE_BYTES
from tests.flowdance_client.test_clients import _free_port, _reward_process

PROC = Path("/proc")


def _children(pid: int) -> list[int]:
    """Live processes whose parent is ``pid`` (from /proc: Linux only)."""
    found = []
    for stat in PROC.glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = (PROC / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited; whoever adopted it has not reaped it yet


@pytest.mark.skipif(not PROC.is_dir(), reason="reads processes from /proc (Linux)")
def test_the_json_worker_decodes_a_large_body_and_ends_with_a_killed_service(model_dir, tmp_path):
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    service = _reward_process(model_dir, port, tmp_path / "reward.log")
    try:
        with RewardClient(url) as client:
            client.wait_ready(120)
        before = set(_children(service.pid))
        flows = np.random.default_rng(0).standard_normal((4, 2, 32, 32)).astype(np.float32)
        body = codec.encode({"flows": flows, "windows": np.zeros((4, 121, 35), np.float32)}, reward_pb2.RewardRequest, codec.JSON)
        assert len(body) > INLINE_BYTES  # decoded in the worker process, not inline
        answer = httpx.post(f"{url}/reward", content=body, headers={"Content-Type": codec.JSON}, timeout=60)
        assert answer.status_code == 200, answer.text
        assert len(answer.json()["similarity"]["data"]) == 4
        workers = set(_children(service.pid)) - before
        assert workers, "no worker process was started for the large JSON body"
        service.send_signal(signal.SIGKILL)
        service.wait(timeout=30)
        deadline = time.monotonic() + 15
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in workers if _alive(pid)], "the JSON worker outlived its service"
    finally:
        if service.poll() is None:
            service.kill()
            service.wait()
