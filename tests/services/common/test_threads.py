"""Worker threads run at a lower CPU priority than the thread that made them (the event loop's)."""

import os
import threading

import pytest

from services.common.threads import WORKER_NICE, worker_pool, yield_to_event_loop


def _nice() -> int:
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="thread priorities are a POSIX feature")
def test_a_worker_thread_is_niced_and_its_caller_is_not():
    caller = _nice()
    seen = {}

    def work():
        yield_to_event_loop()
        seen["worker"] = _nice()

    thread = threading.Thread(target=work)
    thread.start()
    thread.join()
    assert seen["worker"] == min(19, caller + WORKER_NICE)
    assert _nice() == caller  # a per-thread setting: the calling thread keeps its priority


def test_the_pool_threads_are_niced():
    caller = _nice()
    with worker_pool("test") as pool:
        assert pool.submit(_nice).result() == min(19, caller + WORKER_NICE)
