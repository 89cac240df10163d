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

The delay bound is absolute, and what it admits depends on the request: 64 one-row requests at
~1.2 ms a row fit in 100 ms while the service answered no more of them than of 16 (the p99 went
from 30 to 104 ms for nothing). So the door also keeps a limit it learns from the service's own
throughput (`RowLimit`): no more rows in flight than a margin over the fewest with which the
service reached nearly its best throughput, as BBR keeps a TCP sender's data in flight at a gain
over the bandwidth-delay product it measured instead of filling the bottleneck's buffer; and, as
BBR probes for more bandwidth, a window now and then runs at twice the limit, so that a limit
learnt while few rows were offered climbs when more of them pay.

A refused client that asks for one (``Retry-Ticket: ask``) is given a ticket with its 503 (the
``Retry-Ticket`` header) and sends it back with its retry. Without tickets the refused clients
wait outside in no order: an admitted client sends again the moment it is answered and takes the
room that a refused one was told would be free, so the same client can lose again and again. With
them, from the time a ticket is due back (and, should its holder be refused again, until it gets
in) its rows count ahead of every request that brings no earlier ticket: refused clients get in in
the order they were refused, each told to come back when the rows over the room ahead of it should
have drained. Until then the room is anyone's: holding it from the refusal on kept the service
idle while its holders waited outside (at 4x overload with one-row requests, half the answers).
"""

from __future__ import annotations

import functools
import math
import re
import time
from collections import deque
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

# RowLimit: the throughput of a window of at least WINDOW_S and WINDOW_REQUESTS answered requests
# (shorter windows on 2 cores swing by more than the tolerance) in which the door was empty less
# than MOST_IDLE of the time is filed under the mean rows in flight during it, in buckets a factor
# 2^(1/BUCKETS_PER_DOUBLING) apart. The knee climbs to the fewest rows beyond which no bucket's
# throughput rose by more than LIMIT_TOLERANCE (noise) and a LIMIT_ELASTICITY power of the rows: a
# doubling of the rows must bring 2^0.25 = 19 % more answers, and a factor 1/0.9 on top, to be worth
# its latency (by Little's law the rest of the doubling is latency). It comes down only to rows
# whose throughput came within LIMIT_TOLERANCE of the best: the windows run at the limit have fewer
# rows in flight than it while refused clients stay away, and with the climbing rule both ways
# each of them pulled the knee down a bucket (16 clients of 8 rows retrying their 503s: 65 -> 49
# rows in 4 s, at 12 % under the best). The limit is LIMIT_GAIN times the knee: a margin for
# batches to form while others run, and few enough rows that the admitted latency stays within
# about LIMIT_GAIN of the latency at the knee. Rows that pay that much become the knee,
# so the limit climbs while more rows pay (a larger batch on a GPU). The elasticity term matters
# once probes (below) measure rows far above the knee: with the tolerance alone, twice the rows for
# 11 % more answers were worth it, and the one-row 4x overload's limit climbed on answers that
# more rows bought at 5-16 % (64 rows against 13) to an admitted p99 of 2.40x the p99 at capacity.
# Where more rows keep paying, they pay far more: 16 clients of 8 rows, 32 % more answers for 1.49x
# the rows (an elasticity of 0.7).
# Buckets are closer than the gain (2^(1/4) = 1.19 against 1.25), so the windows run at the limit
# fall in a bucket above the knee's: at 2^(1/2) apart they fell in the knee's own, pulled its rows
# up and the limit with them, a step at a time to 1.4x the knee.
# Buckets do not expire: with ones that did (30 s, and probing windows below the knee to see it
# again), each probe compared the knee only with the throughput at the limit, the buckets above
# went stale, and the knee walked down a step at a time; at 4x overload with one-row requests it
# ended at ~7 rows and 21 % less throughput than no limit (bench.overload --items 1). A window in
# which the door stood empty measured its clients, not the service: light load gives the same
# throughput at any rows in flight, and such windows set a knee below one row. (It empties for
# moments at full load too, when a batch's answers go out before the next requests come in.)
MOST_IDLE = 0.05
WINDOW_S = 0.5
WINDOW_REQUESTS = 20
BUCKETS_PER_DOUBLING = 4
LIMIT_TOLERANCE = 0.1
LIMIT_ELASTICITY = 0.25
LIMIT_GAIN = 1.25
# Probes: the windows run at the limit measure only the rows below it (a mean of 1.08x the knee at
# 16 clients x 8 rows, as requests of 8 rows leave gaps under a cap of 1.25x), so a throughput that
# keeps rising with more rows never shows a step of more than it needs, and a knee learnt low
# stays: 1,024-1,591 answered items/s against 1,977-2,155 without the limit, the refused clients
# starving (bench.reward_load --concurrency 16 --items 8 --frame-size 24 --max-delay-ms 100).
# So one window in a while runs at PROBE_GAIN x the limit, as BBR's probing phase sends at a gain
# over the bandwidth it measured: the first PROBE_FIRST_S after the first window, then twice as long
# after each probe that left the knee where it was, up to PROBE_MOST_S, and PROBE_FIRST_S again
# after one that moved it up. Backing off keeps the probes (latency up to PROBE_GAIN x the limit's)
# to about 1 % of the time where more rows do not pay, so that they stay out of the p99.
PROBE_GAIN = 2.0
PROBE_FIRST_S = 2.0
PROBE_MOST_S = 60.0
# Weight of a new window in its bucket's running figures.
BUCKET_WEIGHT = 0.3
# Tickets (the header names what a client sends and gets back): at most MAX_TICKETS out at once;
# beyond them a refusal carries none (the client then retries as it would without one). A ticket
# is forgotten the grace (ticket_grace_ms) after it was due: a client that waits as told arrives
# within a round trip and a wake-up of its thread, and one that went away holds its rows no longer.
TICKET_HEADER = "Retry-Ticket"
MAX_TICKETS = 256


@dataclass
class Ticket:
    """The rows held for a refused client told to come back at ``due``, from ``held_from`` (its
    first due time) until ``expires``."""

    rows: int
    due: float
    expires: float
    held_from: float


@dataclass
class Passage:
    """A request the door let through: its Content-Type and Content-Length, for `Admission.admit` to
    learn bytes per row from, and the rows held for it from the door until `admit` counts its real
    ones (or it ends without reaching `admit`)."""

    admission: Admission
    media: bytes | None
    body_bytes: int | None
    rows: int = 0
    # The request asked for a ticket should it be refused (it sent Retry-Ticket); ``ticket``: the
    # one it brought back, if still out.
    wants_ticket: bool = False
    ticket: int | None = None
    # When the ticket brought back began to hold its rows: kept from the door to `admit`, should
    # the request's real rows be refused there, so that it keeps its place.
    held_from: float | None = None


# The endpoint runs in the door's task or a task it started, so it sees the door's passage.
_PASSAGE: ContextVar[Passage | None] = ContextVar("passage", default=None)


class RowLimit:
    """The most rows in flight worth admitting, learnt from throughput (rows answered per second)
    against rows in flight, window by window; None until a window has been measured. During a
    probe window (`probing`) the limit is PROBE_GAIN times higher.

    `changed` is told the rows in flight (admitted and at the door) whenever they change, and
    `answered` each answered request's rows; both close the window once it is long enough.
    """

    def __init__(self) -> None:
        # floor(BUCKETS_PER_DOUBLING x log2(rows)) -> running (rows in flight, rows answered per second)
        self.buckets: dict[int, tuple[float, float]] = {}
        self._start: float | None = None
        self._last = 0.0
        self._rows_now = 0
        self._area = 0.0  # rows in flight x seconds, over the window
        self._rows_answered = 0
        self._requests = 0
        self._idle = 0.0  # seconds of the window with no rows in flight
        self._knee_key: int | None = None  # the knee's bucket, worked out when a window is filed
        self.probing = False
        self._probe_every = PROBE_FIRST_S
        self._probe_at: float | None = None  # when the next probe window starts

    def limit(self) -> float | None:
        """The rows in flight to admit at most, LIMIT_GAIN x the knee (PROBE_GAIN x that in a probe
        window); None before any window."""
        knee = self.knee()
        if knee is None:
            return None
        return knee * LIMIT_GAIN * (PROBE_GAIN if self.probing else 1.0)

    def knee(self) -> float | None:
        """Rows in flight of the knee's bucket (see LIMIT_ELASTICITY); None before any window."""
        return None if self._knee_key is None else self.buckets[self._knee_key][0]

    def changed(self, rows_in_flight: int, now: float) -> None:
        """Rows in flight are ``rows_in_flight`` from ``now`` on."""
        if self._start is None:
            self._start = now
        else:
            self._area += self._rows_now * (now - self._last)
            if not self._rows_now:
                self._idle += now - self._last
        self._last, self._rows_now = now, rows_in_flight
        elapsed = now - self._start
        if elapsed >= WINDOW_S and self._requests >= WINDOW_REQUESTS:
            knee_key = self._knee_key
            if self._idle < MOST_IDLE * elapsed:
                self._file(self._area / elapsed, self._rows_answered / elapsed)
            self._start, self._area, self._idle, self._rows_answered, self._requests = now, 0.0, 0.0, 0, 0
            self._schedule_probe(knee_key, now)

    def _schedule_probe(self, knee_key_before: int | None, now: float) -> None:
        """After a window closed at ``now`` with the knee in bucket ``knee_key_before`` when it
        opened: ends a probe (the next one sooner if it moved the knee to a bucket with more rows,
        else later), or starts one when due."""
        if self.probing:
            self.probing = False
            raised = knee_key_before is not None and self._knee_key is not None and self._knee_key > knee_key_before
            self._probe_every = PROBE_FIRST_S if raised else min(2 * self._probe_every, PROBE_MOST_S)
            self._probe_at = now + self._probe_every
        elif self._probe_at is None:
            if self._knee_key is not None:
                self._probe_at = now + self._probe_every
        elif now >= self._probe_at:
            self.probing = True

    def answered(self, rows: int, rows_in_flight: int, now: float) -> None:
        """A request of ``rows`` rows was answered at ``now``, leaving ``rows_in_flight``."""
        self._rows_answered += rows
        self._requests += 1
        self.changed(rows_in_flight, now)

    def _file(self, rows: float, throughput: float) -> None:
        key = math.floor(BUCKETS_PER_DOUBLING * math.log2(rows))
        if key not in self.buckets:
            self.buckets[key] = (rows, throughput)
        else:
            old_rows, old_throughput = self.buckets[key]
            self.buckets[key] = (old_rows + BUCKET_WEIGHT * (rows - old_rows), old_throughput + BUCKET_WEIGHT * (throughput - old_throughput))
        keys = sorted(self.buckets)
        knee = keys.index(self._knee_key) if self._knee_key is not None else 0

        def nothing_pays_beyond(k: int) -> bool:  # no bucket with more rows beat k by what rows must pay
            rows_k, throughput_k = self.buckets[keys[k]]
            return all(more <= throughput_k * (more_rows / rows_k) ** LIMIT_ELASTICITY / (1 - LIMIT_TOLERANCE) for more_rows, more in (self.buckets[key] for key in keys[k + 1:]))

        if not nothing_pays_beyond(knee):
            knee = next(k for k in range(knee + 1, len(keys)) if nothing_pays_beyond(k))  # the top always holds
        else:
            best = max(throughput for _, throughput in self.buckets.values())
            knee = next(k for k in range(knee + 1) if k == knee or self.buckets[keys[k]][1] >= (1 - LIMIT_TOLERANCE) * best)
        self._knee_key = keys[knee]


class Admission:
    """Rows admitted and not yet answered, at most ``max_rows``, and running estimates of how long
    a row takes to drain and of that time's mean deviation (a finished request took ``elapsed`` for
    the rows ahead of it plus its own).

    A request is admitted when nothing is in flight (so every size that passes validation can be
    served), or when its rows fit under ``max_rows`` and either the estimated time to drain
    everything admitted, itself included, stays within ``max_delay_s``, or all of it fits in
    ``batch_rows`` (the rows of one model batch, which run together whatever their number): a model
    slower than the bound still runs full batches instead of one request at a time. With
    ``adaptive`` it must also stay within the `RowLimit` learnt from the throughput.
    Used from the event loop only.
    """

    @classmethod
    def for_service(cls, name: str, settings: ServiceSettings, metrics: ServiceMetrics) -> Admission:
        """The door of a service: ``queue_size`` rows, the ``max_delay_ms`` bound, ``max_batch`` rows always."""
        return cls(
            name, max_rows=settings.queue_size, max_delay_s=settings.max_delay_ms / 1000, metrics=metrics, batch_rows=settings.max_batch,
            adaptive=settings.adaptive_limit, retry_after_s=settings.retry_after_s, ticket_grace_s=settings.ticket_grace_ms / 1000,
        )

    def __init__(
        self, name: str, *, max_rows: int, max_delay_s: float, metrics: ServiceMetrics, batch_rows: int = 0, adaptive: bool = False, retry_after_s: float = 1.0,
        ticket_grace_s: float = 0.0,
    ) -> None:
        self.name = name
        self.retry_after_s = retry_after_s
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
        self.row_limit = RowLimit() if adaptive else None
        # (due, rows) of the refusals told to come back and not yet due, oldest first.
        self._told: deque[tuple[float, int]] = deque()
        self._told_rows = 0
        self.ticket_grace_s = ticket_grace_s  # 0: no tickets
        # Ticket number -> the rows held for it; numbers rise, so a lower one was refused first.
        self._tickets: dict[int, Ticket] = {}
        self._next_ticket = 1
        self._rejected, self._admitted, self._wait = metrics.rejected.labels(name), metrics.admitted.labels(name), metrics.admission_wait.labels(name)
        self._limit_shown = metrics.admission_row_limit.labels(name)

    def _rows_changed(self) -> None:
        if self.row_limit is not None:
            self.row_limit.changed(self.in_flight + self.at_door, time.monotonic())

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

    def check_door(self, body_bytes: int | None = None, media: bytes | None = None, ticket: bytes | None = None) -> Passage:
        """QueueFull when a request of ``body_bytes`` (its Content-Length) and Content-Type ``media``
        would be refused: called before the body is read and decoded, so that under overload a 503
        costs the service almost nothing and reaches the client at once, not after the decoding
        that `admit` needs to count the rows. ``ticket``: its Retry-Ticket header, if any (a ticket
        number brought back, or ``ask``). Remembers all three for `admit`, and returns the passage."""
        passage = Passage(self, media, body_bytes)
        if ticket is not None and self.ticket_grace_s > 0:
            passage.wants_ticket = True
            number = int(ticket) if ticket.isdigit() and len(ticket) < 20 else None
            if number in self._tickets:
                passage.ticket = number
        _PASSAGE.set(passage)
        self._refuse_beyond_room(self.door_rows(body_bytes, media), passage)
        return passage

    def hold_at_door(self, body_bytes: int | None = None, media: bytes | None = None, ticket: bytes | None = None) -> Passage:
        """`check_door`, then holds the rows the door estimated until `admit` counts the real ones or
        `release` is called (the door's middleware calls it when the request ends); a ticket
        brought back is spent, its rows now held at the door."""
        passage = self.check_door(body_bytes, media, ticket)
        if passage.ticket is not None:
            passage.held_from = self._tickets.pop(passage.ticket).held_from
        passage.rows = self.door_rows(body_bytes, media)
        self.at_door += passage.rows
        self._rows_changed()
        return passage

    def release(self, passage: Passage) -> None:
        """Gives back the rows still held for ``passage`` at the door (none after `admit`)."""
        if passage.rows:
            self.at_door -= passage.rows
            passage.rows = 0
            self._rows_changed()

    def _refuse_beyond_room(self, rows: int, passage: Passage | None = None) -> None:
        """QueueFull unless ``rows`` more fit: an idle door admits any size. A request that brings a
        ticket back counts only the rows in flight ahead of it; any other counts the rows held for
        every ticket out too. The refusal carries the estimated time for the work ahead to drain,
        the client's cue to come back (none before a request has finished, as there is no estimate
        yet), and a ticket if ``passage`` asked for one."""
        now = time.monotonic()
        returning = passage is not None and passage.ticket is not None
        queued = self._held_for_tickets(now, passage.ticket if returning else None)  # tickets before its own
        held = self._held_for_tickets(now, passage.ticket if returning else None, due_only=True)
        ahead = self.in_flight + self.at_door + held
        total = ahead + rows
        if not ahead:
            return
        limit = self.row_limit.limit() if self.row_limit is not None else None
        if self.row_limit is not None:
            self._limit_shown.set(limit or 0.0)
        within_limit = limit is None or total <= limit
        if within_limit and total <= self.max_rows and (total <= self.batch_rows or self.predicted_s(held + rows) <= self.max_delay_s):
            return
        self._rejected.inc()
        reading = f" and ~{self.at_door} being read" if self.at_door else ""
        reading += f", {held} held for clients refused before" if held else ""
        if not within_limit:
            bound = f"{limit:.0f} rows, learnt from its throughput (--adaptive-limit)"
        else:
            bound = f"{self.max_rows}; ~{self.predicted_s(held + rows) * 1000:.0f} ms of work ahead of {rows} more, limit {self.max_delay_s * 1000:.0f} ms"
        ticket = self._issue_ticket(passage, rows, self.in_flight + self.at_door + queued + rows, limit, now)
        wait_s = self._tickets[ticket].due - now if ticket is not None else self._come_back_in(rows, held)
        raise QueueFull(f"{self.name} queue is full ({self.in_flight} rows admitted{reading}, limit {bound})", retry_after_s=wait_s, ticket=ticket)

    def _held_for_tickets(self, now: float, before: int | None, due_only: bool = False) -> int:
        """Rows held for the tickets out at ``now`` (all of them, or those numbered below
        ``before``; with ``due_only``, only those that have come due, even if refused again since);
        forgets the tickets past their grace."""
        if not self._tickets:
            return 0
        held = 0
        for number, ticket in list(self._tickets.items()):
            if ticket.expires <= now:
                del self._tickets[number]
            elif (before is None or number < before) and (not due_only or ticket.held_from <= now):
                held += ticket.rows
        return held

    def _issue_ticket(self, passage: Passage | None, rows: int, total: int, limit: float | None, now: float) -> int | None:
        """The ticket of a refusal of ``rows`` that would make ``total`` rows with those in flight
        and those of the tickets before it (``limit``: the row limit then): the one ``passage``
        brought back (its number kept), a new one if it asked, else None; None too without an
        estimate or with MAX_TICKETS out. It is told to come back when the rows over the room
        should have drained (`room`), not all of them: the tickets' rows keep later arrivals out
        from their due times, and those before it are due back sooner. The drain is reckoned at
        the mean time a row takes, without the spread the other hints add: a holder back early is
        refused again for the cost of a parse and keeps its place, one back late leaves its held
        room idle."""
        if passage is None or not passage.wants_ticket or not self.row_seconds:
            return None
        number = passage.ticket
        if number is None:
            if len(self._tickets) >= MAX_TICKETS:
                return None
            number, self._next_ticket = self._next_ticket, self._next_ticket + 1
        over = max(total - self.room(limit), 0)
        wait_s = retry_hint_s(over * self.row_seconds, self.retry_after_s)
        earlier = self._tickets[number].held_from if number in self._tickets else passage.held_from
        held_from = min(earlier, now + wait_s) if earlier is not None else now + wait_s
        self._tickets[number] = Ticket(rows, now + wait_s, now + wait_s + self.ticket_grace_s, held_from)
        return number

    def room(self, limit: float | None) -> float:
        """The most rows the door lets in, under the row limit ``limit`` (None: none) and the rows
        the delay bound allows at the current estimate (never fewer than one batch's)."""
        per_row = self.row_seconds + DEVIATIONS * self.row_deviation
        by_delay = max(self.batch_rows, self.max_delay_s / per_row) if per_row else math.inf
        return min(limit if limit is not None else math.inf, self.max_rows, by_delay)

    def _come_back_in(self, rows: int, held: int = 0) -> float | None:
        """The Retry-After of a refusal of ``rows`` rows: when the work admitted now, and that of the
        refused requests told to come back before it (not yet due), should have drained, within the
        hint's bounds (`retry_hint_s`), so that each refusal is remembered no longer than its
        client stays away. Without the second term, the clients refused at a full door all come
        back when the admitted work drains and most are refused again: at 4x overload with one-row
        requests, 560 refusals a second took a fifth of the throughput. None before a request has
        finished (no estimate)."""
        if not self.row_seconds:
            return None
        now = time.monotonic()
        while self._told and self._told[0][0] <= now:
            self._told_rows -= self._told.popleft()[1]
        wait_s = retry_hint_s(self.predicted_s(self._told_rows + held), self.retry_after_s)
        self._told.append((now + wait_s, rows))
        self._told_rows += rows
        return wait_s

    @contextmanager
    def admit(self, rows: int) -> Iterator[None]:
        """Holds ``rows`` for the block; QueueFull (answered 503 + Retry-After) when there is no room."""
        passage = _PASSAGE.get()
        own = passage if passage is not None and passage.admission is self else None
        if own is not None:
            self.release(own)  # its own estimate is not ahead of it
        self._refuse_beyond_room(rows, own)
        if own is not None and own.body_bytes and rows:
            self.bytes_per_row[own.media] = max(self.bytes_per_row.get(own.media, 0.0), own.body_bytes / rows)
        ahead = self.in_flight + rows
        self.in_flight += rows
        self._rows_changed()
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
            if completed and self.row_limit is not None:
                self.row_limit.answered(rows, self.in_flight + self.at_door, time.monotonic())
            else:
                self._rows_changed()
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
    if exc.ticket is not None:
        headers[TICKET_HEADER] = str(exc.ticket)
    return error_response(request, 503, f"busy, retry later: {exc}", headers)


def retry_after_ms(drain_s: float, retry_after_s: int) -> int:
    """The Retry-After-Ms of a refusal whose work ahead drains in ``drain_s`` (see `retry_hint_s`)."""
    return round(1000 * retry_hint_s(drain_s, retry_after_s))


def retry_hint_s(drain_s: float, retry_after_s: float) -> float:
    """Seconds a refused client is told to stay away when the work ahead drains in ``drain_s``: at
    least MIN_RETRY_S, at most the whole seconds of Retry-After (a hint sooner than those, never later)."""
    return min(max(drain_s, MIN_RETRY_S), max(retry_after_s, MIN_RETRY_S))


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


_TICKET_NAME = TICKET_HEADER.lower().encode()


def _body_headers(scope: Scope) -> tuple[int | None, bytes | None, bytes | None]:
    """Content-Length (None when absent or malformed: the app answers that; the door only estimates),
    the Content-Type's media type, lower-cased without parameters, and the Retry-Ticket."""
    length, media, ticket = None, None, None
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                length = int(value)
            except ValueError:
                length = None
        elif name == b"content-type":
            media = value.split(b";", 1)[0].strip().lower()
        elif name == _TICKET_NAME:
            ticket = value.strip()
    return length, media, ticket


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
