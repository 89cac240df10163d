"""flowdance's domain core: music features, optical flow, the reward model and its data."""

import os

# torch's OpenMP threads spin while they wait for work unless told otherwise. On 2 shared cores,
# two spinning threads took twice one thread's time for a reward-model step beside another busy
# process; waiting passively, two took no longer than one there (`python -m bench.reward_train
# --beside-busy`), and on otherwise idle cores 0.95x one's time in that run, 0.6-0.8x in earlier
# sittings the same day. OpenMP reads the variable when torch loads, so it is set here, before
# any module of the package imports torch; a value the user set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def usable_cores() -> int:
    """The CPU cores this process may use: ``OMP_NUM_THREADS`` where set (Ray sets it to the CPUs
    it reserved for a task, so several trainers on one node do not each take every core), else the
    cores it may run on."""
    omp = os.environ.get("OMP_NUM_THREADS", "").strip()
    if omp.isdigit() and int(omp) > 0:
        return int(omp)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
