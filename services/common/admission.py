"""Admission control at the door: a request's rows are counted when it arrives, and it is refused
(503 + Retry-After) before any flow or model work when the rows already admitted would keep it
waiting longer than a bound.

The door sees only the headers, so it estimates a request's rows from its Content-Length and the
most bytes per row an admitted request of the same Content-Type has had (JSON rows are many times
protobuf's): never more rows than a request like the earlier ones holds, and, under overload,
the requests that will not fit are refused there rather than after their body is read and
decoded (which, for bodies decoded on a worker thread that yields to the event loop, took 60 ms
at the p99 at 4x overload on 2 cores).
"""

from __future__ import annotations

import functools
import re
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from services.common.batcher import QueueFull
from services.common.errors import error_response
from services.common.metrics import ServiceMetrics

# Weight of the newest request in the running estimate of the seconds one row takes.
EWMA_WEIGHT = 0.2
# The Content-Type and Content-Length of the request the door let through, for `Admission.admit` to
# learn bytes per row from (the endpoint runs in the door's task or a task it started, so it sees
# the door's value).
_BODY: ContextVar[tuple[bytes | None, int | None]] = ContextVar("body", default=(None, None))


class Admission:
    """Rows admitted and not yet answered, at most ``max_rows``, and a running estimate of how long
    a row takes to drain (a finished request took ``elapsed`` for the rows ahead of it plus its own).

    A request is admitted when nothing is in flight (so every size that passes validation can be
    served), or when its rows fit under ``max_rows`` and the estimated time to drain everything
    admitted, itself included, stays within ``max_delay_s``. Used from the event loop only.
    """

    def __init__(self, name: str, *, max_rows: int, max_delay_s: float, metrics: ServiceMetrics) -> None:
        self.name = name
        self.max_rows = max_rows
        self.max_delay_s = max_delay_s
        self.in_flight = 0
        self.row_seconds = 0.0
        # Per Content-Type, the most of any admitted request that came through the door.
        self.bytes_per_row: dict[bytes | None, float] = {}
        self._rejected, self._admitted = metrics.rejected.labels(name), metrics.admitted.labels(name)

    def predicted_s(self, rows: int) -> float:
        return (self.in_flight + rows) * self.row_seconds

    def door_rows(self, body_bytes: int | None, media: bytes | None = None) -> int:
        """Rows a body of ``body_bytes`` and Content-Type ``media`` holds at least, if it is like the
        admitted ones: 1 until one of that type has been admitted, or without a length."""
        per_row = self.bytes_per_row.get(media)
        if not body_bytes or not per_row:
            return 1
        return max(1, int(body_bytes // per_row))

    def check_door(self, body_bytes: int | None = None, media: bytes | None = None) -> None:
        """QueueFull when a request of ``body_bytes`` (its Content-Length) and Content-Type ``media``
        would be refused: called before the body is read and decoded, so that under overload a 503
        costs the service almost nothing and reaches the client at once, not after the decoding
        that `admit` needs to count the rows. Remembers both for `admit`."""
        _BODY.set((media, body_bytes))
        self._refuse_beyond_room(self.door_rows(body_bytes, media))

    def _refuse_beyond_room(self, rows: int) -> None:
        """QueueFull unless ``rows`` more fit: an idle door admits any size."""
        if not self.in_flight or (self.in_flight + rows <= self.max_rows and self.predicted_s(rows) <= self.max_delay_s):
            return
        self._rejected.inc()
        raise QueueFull(
            f"{self.name} queue is full ({self.in_flight} rows admitted, limit {self.max_rows}; "
            f"~{self.predicted_s(rows) * 1000:.0f} ms of work ahead of {rows} more, limit {self.max_delay_s * 1000:.0f} ms)"
        )

    @contextmanager
    def admit(self, rows: int) -> Iterator[None]:
        """Holds ``rows`` for the block; QueueFull (answered 503 + Retry-After) when there is no room."""
        self._refuse_beyond_room(rows)
        media, body_bytes = _BODY.get()
        if body_bytes and rows:
            self.bytes_per_row[media] = max(self.bytes_per_row.get(media, 0.0), body_bytes / rows)
        ahead = self.in_flight + rows
        self.in_flight += rows
        self._admitted.set(self.in_flight)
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
                self.row_seconds = sample if self.row_seconds == 0.0 else (1 - EWMA_WEIGHT) * self.row_seconds + EWMA_WEIGHT * sample


def busy_response(request: Request, exc: QueueFull, retry_after_s: int) -> Response:
    """The 503 of a full queue, with Retry-After: from the door and from any QueueFull raised later."""
    return error_response(request, 503, f"busy, retry later: {exc}", {"Retry-After": str(retry_after_s)})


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
        if admission is not None:
            try:
                admission.check_door(*_body_headers(scope))
            except QueueFull as exc:
                return await busy_response(Request(scope), exc, self._retry_after_s)(scope, receive, send)
        await self.app(scope, receive, send)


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
