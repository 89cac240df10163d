"""Admission control at the door: a request's rows are counted when it arrives, and it is refused
(503 + Retry-After) before any flow or model work when the rows already admitted would keep it
waiting longer than a bound.

A refusal also says, in ``Retry-After-Ms`` (the header OpenAI's and Azure's APIs send for the same
purpose), how long the work ahead should take to drain. ``Retry-After`` counts whole seconds, and
a client told to wait 1 s for a queue that drains in 100 ms loses ten times what the bound saves
it; with the finer hint a tight bound costs a refused client little, so the default bound can be
one that keeps the admitted latency near the unloaded one.

The door sees only the headers, so it estimates a request's rows from its Content-Length and the
most bytes per row an admitted request of the same Content-Type has had (JSON rows are many times
protobuf's): never more rows than a request like the earlier ones holds, and, under overload,
the requests that will not fit are refused there rather than after their body is read and
decoded (which, for bodies decoded on a worker thread that yields to the event loop, took 60 ms
at the p99 at 4x overload on 2 cores). Those estimated rows are held from the door until the
request is admitted with its real rows, so the requests still being decoded count too.
"""

from __future__ import annotations

import functools
import re
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from services.common.batcher import QueueFull
from services.common.errors import error_response
from services.common.metrics import ServiceMetrics
from services.common.settings import ServiceSettings

# Weight of the newest request in the running estimate of the seconds one row takes, and in that
# of its mean deviation (RFC 6298's RTTVAR weight, 1/4).
EWMA_WEIGHT = 0.2
DEVIATION_WEIGHT = 0.25
# A request is admitted when it would finish within the bound even with rows this many mean
# deviations slower than the mean, as TCP's retransmission timeout is the mean round trip plus 4
# deviations: the bound then holds for most admitted requests, not for the typical one. With the
# mean alone, admitted requests took 1.35x the bound at the p99 (bench.overload, 4x, 2 cores).
DEVIATIONS = 2.0
# Bounds of the Retry-After-Ms hint: no sooner than this (a retry costs the loop a parse and an
# answer), and never later than the whole seconds of Retry-After.
MIN_RETRY_S = 0.02


@dataclass
class Passage:
    """A request the door let through: its Content-Type and Content-Length, for `Admission.admit` to
    learn bytes per row from, and the rows held for it from the door until `admit` counts its real
    ones (or it ends without reaching `admit`)."""

    admission: Admission
    media: bytes | None
    body_bytes: int | None
    rows: int = 0


# The endpoint runs in the door's task or a task it started, so it sees the door's passage.
_PASSAGE: ContextVar[Passage | None] = ContextVar("passage", default=None)


class Admission:
    """Rows admitted and not yet answered, at most ``max_rows``, and running estimates of how long
    a row takes to drain and of that time's mean deviation (a finished request took ``elapsed`` for
    the rows ahead of it plus its own).

    A request is admitted when nothing is in flight (so every size that passes validation can be
    served), or when its rows fit under ``max_rows`` and either the estimated time to drain
    everything admitted, itself included, stays within ``max_delay_s``, or all of it fits in
    ``batch_rows`` (the rows of one model batch, which run together whatever their number): a model
    slower than the bound still runs full batches instead of one request at a time.
    Used from the event loop only.
    """

    @classmethod
    def for_service(cls, name: str, settings: ServiceSettings, metrics: ServiceMetrics) -> Admission:
        """The door of a service: ``queue_size`` rows, the ``max_delay_ms`` bound, ``max_batch`` rows always."""
        return cls(name, max_rows=settings.queue_size, max_delay_s=settings.max_delay_ms / 1000, metrics=metrics, batch_rows=settings.max_batch)

    def __init__(self, name: str, *, max_rows: int, max_delay_s: float, metrics: ServiceMetrics, batch_rows: int = 0) -> None:
        self.name = name
        self.max_rows = max_rows
        self.max_delay_s = max_delay_s
        self.batch_rows = batch_rows
        self.in_flight = 0
        # Rows of requests let through the door whose bodies are still being read and decoded: without
        # them a burst of arrivals would all pass the door before the first one was counted.
        self.at_door = 0
        self.row_seconds = 0.0
        self.row_deviation = 0.0
        # Per Content-Type, the most of any admitted request that came through the door.
        self.bytes_per_row: dict[bytes | None, float] = {}
        self._rejected, self._admitted, self._wait = metrics.rejected.labels(name), metrics.admitted.labels(name), metrics.admission_wait.labels(name)

    def predicted_s(self, rows: int) -> float:
        """Seconds until everything admitted or let through the door drains, and ``rows`` more, if
        rows run DEVIATIONS mean deviations slower than the mean."""
        return (self.in_flight + self.at_door + rows) * (self.row_seconds + DEVIATIONS * self.row_deviation)

    def door_rows(self, body_bytes: int | None, media: bytes | None = None) -> int:
        """Rows a body of ``body_bytes`` and Content-Type ``media`` holds at least, if it is like the
        admitted ones: 1 until one of that type has been admitted, or without a length."""
        per_row = self.bytes_per_row.get(media)
        if not body_bytes or not per_row:
            return 1
        return max(1, int(body_bytes // per_row))

    def check_door(self, body_bytes: int | None = None, media: bytes | None = None) -> Passage:
        """QueueFull when a request of ``body_bytes`` (its Content-Length) and Content-Type ``media``
        would be refused: called before the body is read and decoded, so that under overload a 503
        costs the service almost nothing and reaches the client at once, not after the decoding
        that `admit` needs to count the rows. Remembers both for `admit`, and returns the passage."""
        passage = Passage(self, media, body_bytes)
        _PASSAGE.set(passage)
        self._refuse_beyond_room(self.door_rows(body_bytes, media))
        return passage

    def hold_at_door(self, body_bytes: int | None = None, media: bytes | None = None) -> Passage:
        """`check_door`, then holds the rows the door estimated until `admit` counts the real ones or
        `release` is called (the door's middleware calls it when the request ends)."""
        passage = self.check_door(body_bytes, media)
        passage.rows = self.door_rows(body_bytes, media)
        self.at_door += passage.rows
        return passage

    def release(self, passage: Passage) -> None:
        """Gives back the rows still held for ``passage`` at the door (none after `admit`)."""
        self.at_door -= passage.rows
        passage.rows = 0

    def _refuse_beyond_room(self, rows: int) -> None:
        """QueueFull unless ``rows`` more fit: an idle door admits any size. The refusal carries the
        estimated time for the work admitted now to drain, the client's cue to come back (none
        before a request has finished, as there is no estimate yet)."""
        ahead = self.in_flight + self.at_door
        total = ahead + rows
        if not ahead or (total <= self.max_rows and (total <= self.batch_rows or self.predicted_s(rows) <= self.max_delay_s)):
            return
        self._rejected.inc()
        reading = f" and ~{self.at_door} being read" if self.at_door else ""
        raise QueueFull(
            f"{self.name} queue is full ({self.in_flight} rows admitted{reading}, limit {self.max_rows}; "
            f"~{self.predicted_s(rows) * 1000:.0f} ms of work ahead of {rows} more, limit {self.max_delay_s * 1000:.0f} ms)",
            retry_after_s=self.predicted_s(0) if self.row_seconds else None,
        )

    @contextmanager
    def admit(self, rows: int) -> Iterator[None]:
        """Holds ``rows`` for the block; QueueFull (answered 503 + Retry-After) when there is no room."""
        passage = _PASSAGE.get()
        own = passage if passage is not None and passage.admission is self else None
        if own is not None:
            self.release(own)  # its own estimate is not ahead of it
        self._refuse_beyond_room(rows)
        if own is not None and own.body_bytes and rows:
            self.bytes_per_row[own.media] = max(self.bytes_per_row.get(own.media, 0.0), own.body_bytes / rows)
        ahead = self.in_flight + rows
        self.in_flight += rows
        self._admitted.set(self.in_flight)
        self._wait.set(self.predicted_s(0))
        started = time.monotonic()
        completed = False
        try:
            yield
            completed = True
        finally:
            self.in_flight -= rows
            self._admitted.set(self.in_flight)
            if completed:
                sample = (time.monotonic() - started) / ahead
                if self.row_seconds == 0.0:
                    self.row_seconds = sample
                else:
                    self.row_deviation = (1 - DEVIATION_WEIGHT) * self.row_deviation + DEVIATION_WEIGHT * abs(sample - self.row_seconds)
                    self.row_seconds = (1 - EWMA_WEIGHT) * self.row_seconds + EWMA_WEIGHT * sample
            self._wait.set(self.predicted_s(0))


def busy_response(request: Request, exc: QueueFull, retry_after_s: int) -> Response:
    """The 503 of a full queue, from the door and from any QueueFull raised later: ``Retry-After:
    retry_after_s`` (whole seconds, for clients that read only that), and ``Retry-After-Ms`` when
    the refusal knows when the work ahead drains (see `retry_after_ms`)."""
    headers = {"Retry-After": str(retry_after_s)}
    if exc.retry_after_s is not None:
        headers["Retry-After-Ms"] = str(retry_after_ms(exc.retry_after_s, retry_after_s))
    return error_response(request, 503, f"busy, retry later: {exc}", headers)


def retry_after_ms(drain_s: float, retry_after_s: int) -> int:
    """The Retry-After-Ms of a refusal whose work ahead drains in ``drain_s``: at least MIN_RETRY_S,
    at most the whole seconds of Retry-After (a hint sooner than those, never later)."""
    return round(1000 * min(max(drain_s, MIN_RETRY_S), max(retry_after_s, MIN_RETRY_S)))


class Door:
    """Plain ASGI middleware that refuses a POST to a guarded path with 503 + Retry-After when its
    admission has no room for the rows its Content-Length suggests (`Admission.door_rows`), before
    routing, dependencies or reading the body: under overload a refusal then costs the service
    about what an HTTP parse does.

    ``doors`` (path -> Admission) is read on every request, so an app can fill it in its lifespan.
    A path may be a template whose ``{name}`` parts match one path segment each, as in a route
    (``/v2/models/{model}/infer``); exact paths are looked up first.
    """

    def __init__(self, app: ASGIApp, doors: dict[str, Admission], retry_after_s: int) -> None:
        self.app = app
        self.doors = doors
        self._retry_after_s = retry_after_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        admission = door_for(self.doors, scope["path"]) if scope["type"] == "http" and scope["method"] == "POST" else None
        if admission is None:
            return await self.app(scope, receive, send)
        try:
            passage = admission.hold_at_door(*_body_headers(scope))
        except QueueFull as exc:
            return await busy_response(Request(scope), exc, self._retry_after_s)(scope, receive, send)
        try:
            await self.app(scope, receive, send)
        finally:
            admission.release(passage)


def _body_headers(scope: Scope) -> tuple[int | None, bytes | None]:
    """Content-Length (None when absent or malformed: the app answers that; the door only estimates)
    and the Content-Type's media type, lower-cased without parameters."""
    length, media = None, None
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                length = int(value)
            except ValueError:
                length = None
        elif name == b"content-type":
            media = value.split(b";", 1)[0].strip().lower()
    return length, media


@functools.lru_cache(maxsize=64)
def _template(path: str) -> re.Pattern[str]:
    """The regex of a path template: each ``{name}`` matches one non-empty segment."""
    return re.compile("".join("[^/]+" if part.startswith("{") else re.escape(part) for part in re.split(r"(\{[^}/]*\})", path)))


def door_for(doors: dict[str, Admission], path: str) -> Admission | None:
    """The admission guarding ``path``: its exact entry, else the first template that matches it."""
    admission = doors.get(path)
    if admission is not None:
        return admission
    for template, candidate in doors.items():
        if "{" in template and _template(template).fullmatch(path):
            return candidate
    return None
