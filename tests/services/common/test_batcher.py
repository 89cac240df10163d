"""The micro-batcher with a plain function in place of a model."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from services.common.batcher import MicroBatcher, QueueFull
from services.common.metrics import ServiceMetrics


class Recorder:
    """fn = (2x, row sums), recording each batch's shape; optionally held at a gate."""

    def __init__(self) -> None:
        self.shapes: list[tuple[int, ...]] = []
        self.gate = threading.Event()
        self.gate.set()

    def __call__(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.gate.wait(10)
        self.shapes.append(batch.shape)
        if np.isnan(batch).any():
            raise ValueError("nan in batch")
        return batch * 2, batch.reshape(len(batch), -1).sum(axis=1)


def make(fn, **kwargs) -> MicroBatcher:
    options = {"max_batch": 8, "max_wait_ms": 50.0, "queue_size": 64, **kwargs}
    batcher = MicroBatcher("test", fn, metrics=ServiceMetrics(), **options)
    batcher.start()
    return batcher


async def run_all(batcher, arrays):
    return await asyncio.gather(*(batcher.run(a) for a in arrays), return_exceptions=True)


def test_concurrent_jobs_share_executions_and_get_their_own_rows_back():
    fn = Recorder()
    batcher = make(fn)
    arrays = [np.full((k, 3), float(i)) for i, k in enumerate([1, 2, 3, 1, 1])]
    results = asyncio.run(run_all(batcher, arrays))
    batcher.stop()
    assert sum(s[0] for s in fn.shapes) == 8 and len(fn.shapes) < len(arrays)
    for i, (doubled, sums) in enumerate(results):
        np.testing.assert_array_equal(doubled, np.full((len(arrays[i]), 3), 2.0 * i))
        np.testing.assert_array_equal(sums, np.full(len(arrays[i]), 3.0 * i))


def test_a_request_larger_than_max_batch_runs_in_max_batch_chunks():
    fn = Recorder()
    batcher = make(fn, max_batch=4, max_wait_ms=0.0)
    array = np.arange(10, dtype=float).reshape(10, 1)
    doubled, _ = asyncio.run(batcher.run(array))
    batcher.stop()
    np.testing.assert_array_equal(doubled, array * 2)
    assert [s[0] for s in fn.shapes] == [4, 4, 2]


def test_rows_of_different_shapes_are_never_stacked():
    fn = Recorder()
    batcher = make(fn)
    arrays = [np.ones((1, 2)), np.ones((1, 3)), np.ones((2, 2)), np.ones((1, 3))]
    results = asyncio.run(run_all(batcher, arrays))
    batcher.stop()
    assert sorted(fn.shapes) == [(2, 3), (3, 2)]
    assert [r[0].shape for r in results] == [(1, 2), (1, 3), (2, 2), (1, 3)]


def test_a_full_queue_raises_queue_full_and_frees_up_afterwards():
    fn = Recorder()
    fn.gate.clear()
    batcher = make(fn, max_batch=2, queue_size=4, max_wait_ms=0.0)
    first = batcher._enqueue(np.ones((2, 1)))  # taken by the worker, which then waits at the gate
    while batcher._pending:
        threading.Event().wait(0.01)
    queued = batcher._enqueue(np.ones((4, 1)))
    with pytest.raises(QueueFull, match="4 of 4 rows waiting"):
        batcher._enqueue(np.ones((1, 1)))
    with pytest.raises(QueueFull, match="4 of 4 rows waiting"):
        batcher.check_room(1)
    fn.gate.set()
    for job in first + queued:
        job.future.result(10)
    assert batcher.run_sync(np.ones((1, 1)))[0].shape == (1, 1)
    batcher.stop()


def test_a_failing_batch_fails_its_callers_and_the_worker_lives_on():
    fn = Recorder()
    batcher = make(fn, max_wait_ms=0.0)
    with pytest.raises(ValueError, match="nan in batch"):
        batcher.run_sync(np.full((1, 1), np.nan))
    np.testing.assert_array_equal(batcher.run_sync(np.ones((1, 1)))[0], [[2.0]])
    batcher.stop()


def test_a_lone_job_runs_at_once_when_nothing_else_is_on_its_way():
    # Max wait 2 s: a batch that waited for company would take at least that long.
    batcher = make(Recorder(), max_wait_ms=2000.0, upstream=lambda: 3)
    start = time.monotonic()
    doubled, _ = batcher.run_sync(np.ones((3, 2)))
    lone = time.monotonic() - start
    batcher.stop()
    np.testing.assert_array_equal(doubled, np.full((3, 2), 2.0))
    assert lone < 1.0


def test_a_job_waits_for_rows_still_on_their_way_and_batches_with_them():
    fn = Recorder()
    on_the_way = [5]  # this job's 3 rows and another caller's 2, admitted but not yet queued
    batcher = make(fn, max_wait_ms=5000.0, upstream=lambda: on_the_way[0])
    first = []
    waiter = threading.Thread(target=lambda: first.append(batcher.run_sync(np.ones((3, 2)))))
    waiter.start()
    time.sleep(0.3)
    assert not first and fn.shapes == []  # still waiting for the other 2 rows
    batcher.run_sync(np.zeros((2, 2)))
    waiter.join()
    batcher.stop()
    assert fn.shapes == [(5, 2)]  # one execution for both callers
