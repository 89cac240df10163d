"""Worker threads that give way to the event loop.

A service's CPU work (flow, the encoders, decoding, resizing) runs on threads beside the event
loop that answers HTTP. When that work fills every core, the loop competes with it for CPU time
like any other thread, and /healthz and 503 answers wait behind it (hundreds of ms at 4x overload
on 2 cores). Workers therefore run at a lower CPU priority than the loop: Linux keeps a nice value
per thread, so the loop gets a core as soon as it has something to answer, and the workers still
get all the time it leaves.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

# Nice steps below the event loop: at +10 the kernel gives a runnable loop about 9x the share of a worker.
WORKER_NICE = 10


def yield_to_event_loop() -> None:
    """Lowers the calling thread's CPU priority by WORKER_NICE: call it once, as a worker thread
    starts (a no-op where threads cannot be reniced)."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + WORKER_NICE))
    except (AttributeError, OSError):  # not Linux, or not allowed: priorities stay as they are
        pass


def worker_pool(name: str, max_workers: int | None = None) -> ThreadPoolExecutor:
    """A thread pool whose threads yield to the event loop (for asyncio's default executor)."""
    return ThreadPoolExecutor(max_workers, thread_name_prefix=name, initializer=yield_to_event_loop)
