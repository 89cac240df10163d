"""Dynamic micro-batching: concurrent requests share one model execution on one worker thread."""

from __future__ import annotations

import asyncio
import collections
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from services.common.metrics import ServiceMetrics
from services.common.threads import yield_to_event_loop

BatchFn = Callable[[np.ndarray], tuple[np.ndarray, ...]]


class QueueFull(RuntimeError):
    """The batcher's queue has no room for the job; the caller should answer 503. ``retry_after_s``:
    when the work ahead should have drained, if the raiser knows (sent as ``Retry-After-Ms``);
    ``ticket``: the admission ticket to send back with the retry (sent as ``Retry-Ticket``)."""

    def __init__(self, message: str, retry_after_s: float | None = None, ticket: int | None = None) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s
        self.ticket = ticket


@dataclass
class _Job:
    inputs: np.ndarray
    future: Future = field(default_factory=Future)
    enqueued: float = field(default_factory=time.monotonic)


class MicroBatcher:
    """Runs ``fn`` on one thread over rows gathered from concurrent callers.

    ``fn`` maps an (n, ...) array to a tuple of arrays with n rows each. The worker takes the
    oldest job, waits at most ``max_wait_ms`` from that job's arrival for more, then runs up to
    ``max_batch`` rows of jobs whose rows have the same shape (so flows or frames of different
    sizes are never stacked), and hands each caller its own rows back. At most ``queue_size``
    rows wait at a time; beyond that ``run`` raises QueueFull instead of building a backlog.
    """

    def __init__(
        self, name: str, fn: BatchFn, *, max_batch: int, max_wait_ms: float, queue_size: int, metrics: ServiceMetrics, upstream: Callable[[], int] | None = None
    ) -> None:
        """``upstream``: how many rows are on their way (e.g. admitted at the service's door and not
        yet answered). A batch waits for more rows only while fewer than that are queued: a lone
        client's rows run at once instead of waiting ``max_wait_ms`` for company that is not coming.
        None: always wait."""
        self.name = name
        self._upstream = upstream
        self._fn = fn
        self.max_batch = max_batch
        self._max_wait = max_wait_ms / 1000.0
        self.queue_size = queue_size
        # Bound once: prometheus_client's labels() takes a lock and validates on every call.
        self._rejected, self._pending_gauge = metrics.rejected.labels(name), metrics.pending.labels(name)
        self._queue_seconds, self._compute_seconds = metrics.queue_seconds.labels(name), metrics.compute_seconds.labels(name)
        self._batches, self._items, self._batch_size = metrics.batches.labels(name), metrics.items.labels(name), metrics.batch_size.labels(name)
        self._queue: collections.deque[_Job] = collections.deque()
        self._pending = 0
        self._cond = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._work, name=f"batcher-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Finish the queued jobs, then end the worker."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join()

    async def run(self, inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        """fn(inputs), computed in batches with other callers' rows; QueueFull when there is no room."""
        jobs = self._enqueue(inputs)
        if len(jobs) == 1:
            return await asyncio.wrap_future(jobs[0].future)
        parts = await asyncio.gather(*(asyncio.wrap_future(job.future) for job in jobs))
        return tuple(np.concatenate(column) for column in zip(*parts))

    def run_sync(self, inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        """run() for callers on a plain thread."""
        parts = [job.future.result() for job in self._enqueue(inputs)]
        return tuple(np.concatenate(column) for column in zip(*parts))

    def check_room(self, rows: int) -> None:
        """QueueFull unless ``rows`` would fit now: lets a caller that needs several batchers
        refuse early instead of running work on one whose result it then throws away."""
        with self._cond:
            self._check_room(rows)

    def _check_room(self, rows: int) -> None:
        if self._stopping:
            raise QueueFull(f"{self.name} is shutting down")
        if self._pending + rows > self.queue_size:
            self._rejected.inc()
            raise QueueFull(f"{self.name} queue is full ({self._pending} of {self.queue_size} rows waiting)")

    def _enqueue(self, inputs: np.ndarray) -> list[_Job]:
        # A request bigger than max_batch becomes several jobs, queued together or not at all.
        jobs = [_Job(inputs[i : i + self.max_batch]) for i in range(0, len(inputs), self.max_batch)]
        with self._cond:
            self._check_room(len(inputs))
            self._queue.extend(jobs)
            self._pending += len(inputs)
            self._pending_gauge.set(self._pending)
            self._cond.notify_all()
        return jobs

    def _take_batch(self) -> list[_Job] | None:
        with self._cond:
            while not self._queue and not self._stopping:
                self._cond.wait()
            if not self._queue:
                return None
            deadline = self._queue[0].enqueued + self._max_wait
            while self._pending < self.max_batch and not self._stopping and (self._upstream is None or self._pending < self._upstream()):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            row_shape = self._queue[0].inputs.shape[1:]
            batch, rows, kept = [], 0, collections.deque()
            while self._queue:
                job = self._queue.popleft()
                fits = rows + len(job.inputs) <= self.max_batch
                if job.inputs.shape[1:] == row_shape and (fits or not batch):
                    batch.append(job)
                    rows += len(job.inputs)
                else:
                    kept.append(job)
            self._queue = kept
            self._pending -= rows
            self._pending_gauge.set(self._pending)
            return batch

    def _work(self) -> None:
        yield_to_event_loop()
        while (batch := self._take_batch()) is not None:
            started = time.monotonic()
            for job in batch:
                self._queue_seconds.observe(started - job.enqueued)
            try:
                outputs = self._fn(np.concatenate([job.inputs for job in batch]))
            except Exception as exc:  # handed to every caller of the batch; the worker lives on
                for job in batch:
                    job.future.set_exception(exc)
                continue
            finally:
                self._compute_seconds.observe(time.monotonic() - started)
            rows = sum(len(job.inputs) for job in batch)
            self._batches.inc()
            self._items.inc(rows)
            self._batch_size.observe(rows)
            offset = 0
            for job in batch:
                n = len(job.inputs)
                job.future.set_result(tuple(out[offset : offset + n] for out in outputs))
                offset += n
