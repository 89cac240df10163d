"""Importing ``dance`` makes torch's OpenMP threads wait passively, unless the user said otherwise;
``usable_cores`` says how many cores the process may use."""

from __future__ import annotations

import os
import subprocess
import sys

# Each probe is a fresh interpreter: OpenMP reads the variable once, when torch loads. After a
# matrix product on two threads, the process sleeps 0.3 s: the CPU it spends meanwhile is what its
# idle OpenMP worker burns waiting for the next parallel region.
PROBE = """
import os, time, dance, torch
torch.set_num_threads(2)
x = torch.randn(1000, 1000)
x @ x
started = time.process_time()
time.sleep(0.3)
print(os.environ["OMP_WAIT_POLICY"], time.process_time() - started)
"""


def _policy_and_idle_cpu(env: dict[str, str]) -> tuple[str, float]:
    result = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    policy, seconds = result.stdout.split()
    return policy, float(seconds)


def test_importing_dance_makes_torchs_idle_threads_sleep() -> None:
    policy, idle_cpu = _policy_and_idle_cpu({k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"})
    assert policy == "PASSIVE"
    assert idle_cpu < 0.05


def test_a_wait_policy_the_user_set_is_kept_and_reaches_torch() -> None:
    # ACTIVE spins through the whole sleep: the check above could not pass by accident of timing.
    policy, idle_cpu = _policy_and_idle_cpu({**os.environ, "OMP_WAIT_POLICY": "ACTIVE"})
    assert policy == "ACTIVE"
    assert idle_cpu > 0.1


def test_usable_cores_follow_omp_num_threads_else_the_affinity(monkeypatch):
    from dance import usable_cores

    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert usable_cores() == 3
    for unset in ("", "0", "two"):  # not a positive count: the cores this process may run on
        monkeypatch.setenv("OMP_NUM_THREADS", unset)
        assert usable_cores() == len(os.sched_getaffinity(0))
