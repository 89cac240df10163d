"""Admission control at the door: a request's rows are counted when it arrives, and it is refused
(503 + Retry-After) before any flow or model work when the rows already admitted would keep it
waiting longer than a bound."""

from __future__ import annotations

import functools
import re
import time
from collections.abc import Iterator
from contextlib import contextmanager

from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from services.common.batcher import QueueFull
from services.common.errors import error_response
from services.common.metrics import ServiceMetrics

# Weight of the newest request in the running estimate of the seconds one row takes.
EWMA_WEIGHT = 0.2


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
        self._rejected, self._admitted = metrics.rejected.labels(name), metrics.admitted.labels(name)

    def predicted_s(self, rows: int) -> float:
        return (self.in_flight + rows) * self.row_seconds

    def check_door(self) -> None:
        """QueueFull when even a one-row request would be refused: called before the body is read
        and decoded, so that under overload a 503 costs the service almost nothing and reaches
        the client at once, not after the decoding that `admit` needs to count the rows."""
        self._refuse_beyond_room(1)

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
    admission has no room even for one row, before routing, dependencies or reading the body: under
    overload a refusal then costs the service about what an HTTP parse does.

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
                admission.check_door()
            except QueueFull as exc:
                return await busy_response(Request(scope), exc, self._retry_after_s)(scope, receive, send)
        await self.app(scope, receive, send)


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
