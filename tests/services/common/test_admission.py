"""Admission at the door against hand-worked delays, on a clock the test moves."""

import pytest

from services.common import admission as admission_module
from services.common.admission import Admission
from services.common.batcher import QueueFull
from services.common.metrics import ServiceMetrics


@pytest.fixture
def clock(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(admission_module.time, "monotonic", lambda: now[0])
    return now


def _door(**bounds) -> Admission:
    return Admission("reward", metrics=ServiceMetrics(), **{"max_rows": 64, "max_delay_s": 1.0, **bounds})


def test_an_idle_door_admits_any_size(clock):
    door = _door(max_rows=4)
    with door.admit(1000):  # nothing in flight: every size that passed validation can be served
        assert door.in_flight == 1000
    assert door.in_flight == 0


def test_the_delay_bound_refuses_what_would_wait_too_long(clock):
    door = _door()
    with door.admit(4):
        clock[0] += 0.2  # 4 rows took 0.2 s: 0.05 s a row
    assert door.row_seconds == pytest.approx(0.05)
    with door.admit(4):
        # 4 rows in flight: 20 more would finish (4 + 20) x 0.05 = 1.2 s out, past the 1 s bound ...
        with pytest.raises(QueueFull, match="~1200 ms of work ahead of 20 more, limit 1000 ms"):
            with door.admit(20):
                pass
        # ... while 15 more finish at (4 + 15) x 0.05 = 0.95 s.
        with door.admit(15):
            assert door.in_flight == 19
        clock[0] += 0.4
    # The second request: 0.4 s for the 4 rows ahead of it and its own = 0.1 s a row, weighted 0.2
    # into the estimate (the inner 15-row request took no time on this clock: 0 s a row).
    assert door.row_seconds == pytest.approx(0.8 * (0.8 * 0.05 + 0.2 * 0.0) + 0.2 * 0.1)
    # Its mean deviation (RFC 6298's, weight 1/4), each sample against the mean before it: 0.0125
    # after the 0 s sample, then 0.75 x 0.0125 + 0.25 x |0.1 - 0.04|.
    assert door.row_deviation == pytest.approx(0.75 * 0.0125 + 0.25 * 0.06)


def test_the_row_bound_and_a_failed_request_leave_the_estimate_alone(clock):
    door = _door(max_rows=10, max_delay_s=100.0)
    with door.admit(6):
        clock[0] += 0.6
    with door.admit(6):
        with pytest.raises(QueueFull, match="12|limit 10"):
            with door.admit(6):  # 12 rows would be admitted, over 10
                pass
        with pytest.raises(RuntimeError):
            with door.admit(4):
                clock[0] += 50.0
                raise RuntimeError("the model failed")
        assert door.in_flight == 6  # the failed request's rows were given back
    assert door.row_seconds == pytest.approx(0.8 * 0.1 + 0.2 * (50.0 / 6))


def test_the_rows_of_one_batch_are_admitted_whatever_the_delay_bound(clock):
    door = _door(max_delay_s=0.1, batch_rows=8)
    with door.admit(2):
        clock[0] += 0.2  # 0.1 s a row: a slower model than the 0.1 s bound allows two rows of
    with door.admit(2):
        # (2 + 6) x 0.1 = 0.8 s, 8 times the bound, but 8 rows are what one batch holds ...
        with door.admit(6):
            # ... and one row more is not.
            with pytest.raises(QueueFull, match="~900 ms of work ahead of 1 more"):
                door.check_door()
    with door.admit(1):
        with pytest.raises(QueueFull):  # over a batch and the bound: (1 + 8) x 0.1 s
            with door.admit(8):
                pass


def test_a_refusal_says_when_the_work_ahead_drains_in_retry_after_ms(clock):
    from starlette.requests import Request

    from services.common.admission import busy_response, retry_after_ms

    metrics = ServiceMetrics()
    door = Admission("reward", max_rows=64, max_delay_s=0.1, metrics=metrics)

    def shown() -> float | None:
        return metrics.registry.get_sample_value("flowdance_admission_wait_seconds", {"model": "reward"})

    with door.admit(4):
        clock[0] += 0.1  # 0.025 s a row
    with door.admit(6):
        with pytest.raises(QueueFull) as refused:
            door.check_door(None)  # (6 + 1) x 0.025 = 0.175 s
        # What is admitted (6 rows) drains in 6 x 0.025 = 0.15 s: the hint, not the refused one's
        # own, and what /metrics shows.
        assert refused.value.retry_after_s == pytest.approx(0.15)
        assert shown() == pytest.approx(0.15)
    assert shown() == 0.0  # drained
    request = Request({"type": "http", "method": "POST", "path": "/reward", "headers": [], "query_string": b""})
    response = busy_response(request, refused.value, retry_after_s=1)
    assert response.status_code == 503
    assert (response.headers["retry-after"], response.headers["retry-after-ms"]) == ("1", "150")
    # Never sooner than 20 ms, never later than Retry-After's whole seconds.
    assert [retry_after_ms(s, 1) for s in (0.0, 0.004, 0.15, 0.9994, 3.0)] == [20, 20, 150, 999, 1000]
    assert retry_after_ms(3.0, 2) == 2000
    # A refusal that knows no drain time (the batcher's own) has only Retry-After.
    assert "retry-after-ms" not in busy_response(request, QueueFull("shutting down"), retry_after_s=1).headers


def test_the_door_check_refuses_before_the_rows_are_known_only_when_one_row_would_be(clock):
    door = _door(max_delay_s=1.02)
    door.check_door()  # idle: open
    with door.admit(4):
        clock[0] += 0.2  # 0.05 s a row
    with door.admit(18):
        # (18 + 1) x 0.05 = 0.95 s: one more row still fits under the 1.02 s bound ...
        door.check_door()
        with door.admit(1):
            # ... and with it in flight, (19 + 1) x 0.05 = 1.0 s still does ...
            door.check_door()
            with door.admit(1):
                # ... but not (20 + 1) x 0.05 = 1.05 s.
                with pytest.raises(QueueFull, match="~1050 ms of work ahead of 1 more, limit 1020 ms"):
                    door.check_door()


def test_door_paths_match_exactly_or_by_template_one_segment_per_part():
    exact, templated = _door(), _door()
    doors = {"/reward": exact, "/v2/models/{model_name}/infer": templated}
    assert admission_module.door_for(doors, "/reward") is exact
    assert admission_module.door_for(doors, "/v2/models/flow_encoder/infer") is templated
    for path in ("/reward/x", "/v2/models/infer", "/v2/models/a/b/infer", "/v2/models/a/infer/", "/v2/models/a/inferx", "/x/v2/models/a/infer"):
        assert admission_module.door_for(doors, path) is None, path


def test_the_door_counts_a_body_as_the_rows_its_bytes_held_in_admitted_requests(clock):
    door = _door()
    assert door.door_rows(4000) == 1  # nothing learnt yet: a body is one row at least
    door.check_door(4000)  # the door lets a 4,000-byte body through ...
    with door.admit(4):  # ... and it held 4 rows: 1,000 bytes a row
        clock[0] += 0.2  # 0.05 s a row
    assert door.bytes_per_row == {None: 1000}
    assert [door.door_rows(n) for n in (None, 0, 500, 1000, 4999, 8000)] == [1, 1, 1, 1, 4, 8]
    assert door.door_rows(8000, b"application/json") == 1  # nothing learnt of JSON bodies yet
    door.check_door(2000)
    with door.admit(1):  # 2,000 bytes for 1 row: the estimate keeps the larger rows, 2,000 a row
        pass
    assert door.bytes_per_row == {None: 2000} and door.door_rows(8000) == 4
    door.check_door(None)
    with door.admit(8):
        # The 1-row request took no time: 0.8 x 0.05 = 0.04 s a row, with a mean deviation of
        # 0.25 x |0 - 0.05| = 0.0125, so a row is counted as 0.04 + 2 x 0.0125 = 0.065 s. With 8
        # in flight a 2,000-byte body, 1 row, finishes at (8 + 1) x 0.065 = 0.585 s; a 12,000-byte
        # one, 6 rows, at 0.91 s; a 14,000-byte one, 7 rows, at 0.975 s; an 18,000-byte one, 9
        # rows, at 1.105 s: refused.
        assert (door.row_seconds, door.row_deviation) == pytest.approx((0.04, 0.0125))
        for body in (2000, 12000, 14000):
            door.check_door(body)
        with pytest.raises(QueueFull, match="ahead of 9 more"):
            door.check_door(18000)


def test_rows_let_through_the_door_count_until_admitted_or_released(clock):
    import contextvars

    door = _door(max_delay_s=0.5)
    door.check_door(4000)
    with door.admit(4):  # 1,000 bytes a row
        clock[0] += 0.2  # 0.05 s a row
    # Each request in its own context, as each ASGI request runs in its own task.
    requests = [contextvars.copy_context() for _ in range(3)]
    first = requests[0].run(door.hold_at_door, 4000)  # 4 rows held while its body is read
    second = requests[1].run(door.hold_at_door, 4000)  # (4 + 4) x 0.05 = 0.4 s: fits
    assert (door.at_door, door.in_flight) == (8, 0)
    with pytest.raises(QueueFull, match=r"0 rows admitted and ~8 being read.*~600 ms of work ahead of 4 more"):
        requests[2].run(door.hold_at_door, 4000)  # (8 + 4) x 0.05 = 0.6 s, though none is admitted yet
    door.release(first)  # the first ended without reaching admit (say its body was malformed)
    door.release(first)  # releasing twice gives back nothing more
    assert door.at_door == 4

    def admitted_with_real_rows() -> tuple[int, int]:
        with door.admit(5):
            return door.at_door, door.in_flight

    # The second is admitted with its real rows (5, not the 4 the door guessed): its own held rows
    # are not ahead of it, and they are not held twice.
    assert requests[1].run(admitted_with_real_rows) == (0, 5)
    door.release(second)
    assert (door.at_door, door.in_flight) == (0, 0)
    assert door.bytes_per_row == {None: 1000}  # 4,000 bytes for 5 rows: 800 a row, less than 1,000


def test_the_door_middleware_reads_content_length_and_admit_learns_from_it(clock):
    import asyncio

    from services.common.admission import Door

    door, seen = _door(), []

    async def endpoint(scope, receive, send):
        with door.admit(scope["rows"]):
            seen.append(dict(door.bytes_per_row))

    app = Door(endpoint, {"/reward": door}, retry_after_s=1)

    async def post(length, rows, media=b"application/x-protobuf"):
        headers = [(b"content-type", media)] + ([(b"content-length", length)] if length is not None else [])
        await app({"type": "http", "method": "POST", "path": "/reward", "headers": headers, "rows": rows}, None, None)

    asyncio.run(post(b"3000", 3))
    asyncio.run(post(b"not a number", 2))  # an unparsable length teaches nothing
    asyncio.run(post(None, 2))
    asyncio.run(post(b"30000", 3, b"Application/JSON; charset=utf-8"))  # JSON rows are learnt apart
    protobuf = {b"application/x-protobuf": 1000}
    assert seen == [protobuf, protobuf, protobuf, {**protobuf, b"application/json": 10000}]
    assert door.at_door == 0

    async def failing(scope, receive, send):
        assert door.at_door == 4  # 4,000 bytes held as 4 rows while the body is read ...
        raise ValueError("malformed body")

    with pytest.raises(ValueError):
        asyncio.run(Door(failing, {"/reward": door}, retry_after_s=1)({"type": "http", "method": "POST", "path": "/reward", "headers": [(b"content-type", b"application/x-protobuf"), (b"content-length", b"4000")]}, None, None))
    assert door.at_door == 0  # ... and given back when the request ended without being admitted


def test_refused_clients_are_told_to_come_back_after_those_refused_before_them(clock):
    door = _door(max_delay_s=0.1)
    with door.admit(4):
        clock[0] += 0.2  # 0.05 s a row, no deviation yet
    with door.admit(2):
        hints = []
        for _ in range(3):
            with pytest.raises(QueueFull) as refused:
                door.check_door()  # one row: (2 + 1) x 0.05 = 0.15 s, over the 0.1 s bound
            hints.append(refused.value.retry_after_s)
        # The 2 admitted rows drain in 0.1 s; each refused row told to come back is counted ahead
        # of the next refused one: 0.1, then (2 + 1) x 0.05, then (2 + 2) x 0.05.
        assert hints == pytest.approx([0.1, 0.15, 0.2])
        clock[0] += 0.11  # the first refused client is due back (at 0.1 s): no longer ahead
        with pytest.raises(QueueFull) as refused:
            door.check_door()
        assert refused.value.retry_after_s == pytest.approx((2 + 2) * 0.05)
    # A hint, and the time a refusal is remembered, never exceed Retry-After's whole seconds: the
    # client comes back by then, and would be counted twice.
    door = _door(max_delay_s=0.1, retry_after_s=1)
    with door.admit(4):
        clock[0] += 2.0  # 0.5 s a row
    with door.admit(2):
        hints = []
        for _ in range(3):
            with pytest.raises(QueueFull) as refused:
                door.check_door()
            hints.append(refused.value.retry_after_s)
        assert hints == pytest.approx([1.0, 1.0, 1.0])
        clock[0] += 1.0
        door._come_back_in(1)
        assert door._told_rows == 1  # the three are due back


def test_a_ticket_holds_a_refused_clients_place_until_it_comes_back(clock, monkeypatch):
    door = _door(max_delay_s=0.1, ticket_grace_s=0.1)
    with door.admit(4):
        clock[0] += 0.2  # 0.05 s a row, no deviation yet: the delay bound lets 2 rows in
    with door.admit(2):
        with pytest.raises(QueueFull) as first:
            door.check_door(ticket=b"ask")  # (2 + 1) x 0.05 = 0.15 s > 0.1
        # Told to come back when the row over the room of 2 has drained: 0.05 s.
        assert first.value.ticket == 1 and first.value.retry_after_s == pytest.approx(0.05)
        with pytest.raises(QueueFull) as plain:
            door.check_door()  # no ticket asked for, none given; ticket 1, not due yet, holds nothing
        assert plain.value.ticket is None and "held" not in str(plain.value)
        with pytest.raises(QueueFull) as second:
            door.check_door(ticket=b"ask")  # 2 in flight + ticket 1's row + its own: 2 over
        assert second.value.ticket == 2 and second.value.retry_after_s == pytest.approx(0.1)
        clock[0] += 0.06  # ticket 1 is due back and holds its row, ticket 2 is not
        with pytest.raises(QueueFull, match="1 held for clients refused before"):
            door.check_door()
        with pytest.raises(QueueFull) as early:
            door.check_door(ticket=b"2")  # back early: ticket 1, due, is still ahead of it
        assert early.value.ticket == 2 and early.value.retry_after_s == pytest.approx(0.1)
    clock[0] += 0.05  # ticket 2's first due time: it holds its row from then on, though told to come later
    # The door is empty now, but for the rows held for the two tickets.
    with pytest.raises(QueueFull, match="2 held"):
        door.check_door()
    passage = door.hold_at_door(ticket=b"1")  # ticket 1 comes back: nothing in flight ahead of it
    assert door.at_door == 1 and 1 not in door._tickets
    door.release(passage)
    # Ticket 2 was told to come back 0.1 s after its last refusal; 0.1 s of grace after that it is
    # forgotten, and brought back it is a request like any other that asks for a ticket.
    clock[0] += 0.16
    door.release(door.hold_at_door())
    assert not door._tickets
    with door.admit(2):
        with pytest.raises(QueueFull) as again:
            door.check_door(ticket=b"2")
        assert again.value.ticket == 3
        with pytest.raises(QueueFull) as malformed:
            door.check_door(ticket=b"-1" * 20)  # not a ticket number: asks for one
        assert malformed.value.ticket == 4
        # At most MAX_TICKETS out: a refusal beyond them gets none.
        monkeypatch.setattr(admission_module, "MAX_TICKETS", 2)
        with pytest.raises(QueueFull) as beyond:
            door.check_door(ticket=b"ask")
        assert beyond.value.ticket is None
    off = _door(max_delay_s=0.1)  # ticket_grace_ms 0, the default: no tickets
    with off.admit(4):
        clock[0] += 0.2
    with off.admit(2), pytest.raises(QueueFull) as refused:
        off.check_door(ticket=b"ask")
    assert refused.value.ticket is None


def _window(limit, rows: int, throughput: int, start: float, requests: int = 25) -> float:
    """Half a second with ``rows`` in flight throughout and ``throughput`` rows answered a second,
    in ``requests`` answers; returns its end."""
    per_answer = throughput * 0.5 / requests
    limit.changed(rows, start)
    for k in range(1, requests):
        limit.answered(per_answer, rows, start + 0.5 * k / requests)
    limit.answered(per_answer, rows, start + 0.5)
    return start + 0.5


def test_the_row_limit_is_a_quarter_over_the_fewest_rows_beyond_which_more_rows_did_not_pay():
    from services.common.admission import RowLimit

    limit = RowLimit()
    assert limit.limit() is None  # nothing measured: no limit
    t = _window(limit, 8, 400, 100.0)
    assert limit.limit() == pytest.approx(10)  # one window: its rows are the knee
    t = _window(limit, 16, 800, t)
    t = _window(limit, 32, 850, t)
    # Rows pay when a doubling brings more than 2^0.25 / 0.9 = 1.321x the answers: 8 -> 16 did
    # (800 > 528), 16 -> 32 did not (850 <= 1,057). Knee 16, limit 1.25 x 16.
    assert limit.knee() == pytest.approx(16) and limit.limit() == pytest.approx(20)
    # A window at 17 rows falls in 16's bucket (2^(1/4) apart) and moves it by 0.3 of the gap.
    t = _window(limit, 17, 900, t)
    assert sorted(limit.buckets.values())[1] == pytest.approx((16.3, 830))
    # 20 % more answers for 2.9x the rows are not worth it: at most 830 x (48 / 16.3)^0.25 / 0.9
    # = 1,208 would be (as 850 from 32 rows is not).
    t = _window(limit, 48, 1000, t)
    assert limit.knee() == pytest.approx(16.3)
    assert limit.probing  # 2 s after the first window: a probe (see below) at twice the limit
    assert limit.limit() == pytest.approx(2 * 1.25 * 16.3)
    # 1,400 from 64 rows is: over 830 x (64 / 16.3)^0.25 / 0.9 = 1,298, and over what 32 and 48
    # rows allow (1,123 and 1,194). A new knee: the limit climbs (the probe over).
    t = _window(limit, 64, 1400, t)
    assert not limit.probing
    assert limit.knee() == pytest.approx(64) and limit.limit() == pytest.approx(80)
    # A window in which the door stood empty more than 5 % of the time measured its clients (light
    # load): not filed, or it would make a knee of 0.4 rows.
    limit.changed(0, t)
    limit.changed(1, t + 0.3)
    for k in range(1, 26):
        limit.answered(1, 1, t + 0.3 + 0.2 * k / 25)
    assert len(limit.buckets) == 5
    t += 0.5
    # Fewer than 20 answers do not close a window, however long.
    limit.changed(4, t)
    for k in range(1, 19):
        limit.answered(1, 4, t + k)
    assert len(limit.buckets) == 5


def test_the_knee_comes_down_only_to_rows_within_a_tenth_of_the_best_throughput():
    from services.common.admission import RowLimit

    limit = RowLimit()
    t = _window(limit, 64, 1785, 100.0)
    t = _window(limit, 112, 1871, t)  # 5 % more for 1.75x the rows: does not pay, knee 64
    assert limit.knee() == pytest.approx(64)
    # Windows under the limit while refused clients stay away: 50 rows at 1,650, 88 % of the best.
    # By the climbing rule they would be the knee (64 and 112 rows do not beat them by what rows
    # must pay: 1,785 <= 1,650 x (64 / 50)^0.25 / 0.9 = 1,950), but the knee comes down only to rows
    # within a tenth of the best (1,684).
    t = _window(limit, 50, 1650, t)
    assert limit.knee() == pytest.approx(64)
    t = _window(limit, 50, 1750, t)  # the bucket's running throughput: 1,650 + 0.3 x 100 = 1,680
    assert limit.knee() == pytest.approx(64)
    t = _window(limit, 50, 1750, t)  # 1,701: within a tenth of 1,871
    assert limit.knee() == pytest.approx(50)


def _saturating(rows_in_flight: int) -> float:
    """Rows answered a second by a simulated service whose throughput rises with the rows in flight
    up to 16 and stays at 1,000 beyond (a batch of 16 fills the machine)."""
    return 1000 * min(rows_in_flight, 16) / 16


def _closed_loop(
    door: Admission, clock, clients: int, seconds: float, rows: int = 1, throughput=_saturating, tickets: bool | None = None, waited: list | None = None,
) -> tuple[float, float]:
    """``clients`` clients of ``rows`` rows each, each sending again when answered or when its 503
    says, against a simulated service that answers ``throughput(rows in flight)`` rows a second,
    first come first served: (mean seconds to an answer, rows answered a second). ``tickets``: None,
    the rows go straight to `admit`; else through the door first, the clients asking for tickets
    and bringing them back (True) or not (False). ``waited`` gets each answer's client and seconds
    since the request's first try."""
    from collections import deque

    dt = 0.001
    due = [clock[0]] * clients
    first_try = [clock[0]] * clients
    ticket: list[bytes | None] = [b"ask" if tickets else None] * clients
    in_flight: deque = deque()
    credit, latencies, answered, end = 0.0, [], 0, clock[0] + seconds
    while clock[0] < end:
        for client in range(clients):
            if due[client] is not None and due[client] <= clock[0]:
                try:
                    if tickets is not None:
                        door.hold_at_door(ticket=ticket[client])  # then admit, as an endpoint does
                    held = door.admit(rows)
                    held.__enter__()
                except QueueFull as refused:
                    due[client] = clock[0] + (refused.retry_after_s or 0.02)
                    if tickets and refused.ticket is not None:
                        ticket[client] = str(refused.ticket).encode()
                    continue
                in_flight.append((client, held, clock[0]))
                due[client] = None
        credit = credit + throughput(rows * len(in_flight)) * dt if in_flight else 0.0
        while credit >= rows and in_flight:
            client, held, sent = in_flight.popleft()
            credit -= rows
            held.__exit__(None, None, None)
            latencies.append(clock[0] - sent)
            if waited is not None:
                waited.append((client, clock[0] - first_try[client]))
            answered += rows
            due[client] = first_try[client] = clock[0]
            ticket[client] = b"ask" if tickets else None
        clock[0] += dt
    return sum(latencies) / len(latencies), answered / seconds


@pytest.mark.parametrize("adaptive", [True, False])
def test_at_4x_overload_the_learnt_limit_keeps_latency_near_the_knee_and_the_throughput(clock, adaptive):
    metrics = ServiceMetrics()
    door = Admission("reward", max_rows=1024, max_delay_s=0.1, metrics=metrics, batch_rows=32, adaptive=adaptive)
    # 16 clients fill the simulated service: 1,000 answers a second, 16 ms each.
    capacity_latency, capacity_rate = _closed_loop(door, clock, 16, 10.0)
    assert capacity_latency == pytest.approx(0.016, rel=0.1) and capacity_rate == pytest.approx(1000, rel=0.02)
    latency, rate = _closed_loop(door, clock, 64, 20.0)
    if adaptive:
        # The knee is 16 rows, the limit 20: 20 ms, 1.25x the latency at capacity, at full
        # throughput. One probe window (2 x 20 rows, 0.5 s) falls in these 20 s, and adds ~2 %.
        assert metrics.registry.get_sample_value("flowdance_admission_row_limit", {"model": "reward"}) == pytest.approx(20, rel=0.1)
        assert latency / capacity_latency == pytest.approx(1.25, rel=0.1)
        assert rate >= 0.97 * capacity_rate
    else:
        # The 100 ms bound admits all 64 (64 ms of work at 1 ms a row): 4x the latency, no more answers.
        assert latency / capacity_latency == pytest.approx(4, rel=0.1)


def _rising(rows_in_flight: int) -> float:
    """A service whose throughput keeps rising with the rows in flight, as rows^0.6 (1,000 rows a
    second at 64): a step of 1.25x the rows pays 14 %, under the 1.25^0.25 / 0.9 = 17 % a step must
    pay, while twice the rows pay 52 %, over the 32 % a doubling must."""
    return 1000 * (max(rows_in_flight, 1) / 64) ** 0.6


@pytest.mark.parametrize("adaptive", [True, False])
def test_probes_let_the_limit_climb_where_more_rows_keep_paying(clock, adaptive):
    door = Admission("reward", max_rows=1024, max_delay_s=1.0, metrics=ServiceMetrics(), batch_rows=32, adaptive=adaptive)
    # 8 clients of 8 rows first: the knee is learnt at their 64 rows, the limit 80 ...
    _closed_loop(door, clock, 8, 5.0, rows=8, throughput=_rising)
    # ... then 16 of them. Without probes the windows under the limit of 80 (at most 10 requests
    # of 8 rows) never show a step that pays enough, and some clients would be refused for good.
    latency, rate = _closed_loop(door, clock, 16, 20.0, rows=8, throughput=_rising)
    full = 1000 * 2**0.6  # all 128 rows in flight
    if adaptive:
        assert door.row_limit.limit() >= 128
        assert rate >= 0.95 * full
    else:
        assert rate == pytest.approx(full, rel=0.02)  # the control: no limit, every row admitted


def test_probe_windows_run_at_twice_the_limit_and_back_off_while_they_find_nothing():
    from services.common.admission import RowLimit

    limit = RowLimit()
    t = _window(limit, 16, 800, 100.0)  # knee 16, limit 20; the first probe is due 2 s later
    starts, ends, probing = [], [], False
    for _ in range(400):
        if limit.probing:
            assert limit.limit() == pytest.approx(2 * 1.25 * limit.knee())
            # The first probe finds that 36 rows answer 1,200 a second (over the 800 x (36 /
            # 16.8)^0.25 / 0.9 = 1,076 that would not pay): the knee climbs to 36; every later
            # probe (72 rows) finds no more.
            t = _window(limit, 36 if not starts[1:] else 72, 1200, t)
        else:
            t = _window(limit, 17 if not starts else 40, 800 if not starts else 1200, t)
        if limit.probing and not probing:
            starts.append(t)
        elif probing and not limit.probing:
            ends.append(t)
        probing = limit.probing
    assert starts[0] == pytest.approx(100.5 + 2.0)
    assert limit.knee() == pytest.approx(36) and limit.limit() == pytest.approx(45)
    # One window each; 2 s after the probe that raised the knee, then twice as long after each
    # that did not, up to 60 s.
    assert [end - start for start, end in zip(starts, ends)] == pytest.approx([0.5] * len(ends))
    assert [start - end for end, start in zip(ends, starts[1:])] == pytest.approx([2, 4, 8, 16, 32, 60, 60])


def test_windows_run_at_the_limit_do_not_pull_the_knee_up():
    from services.common.admission import RowLimit

    limit = RowLimit()
    t = _window(limit, 16, 1000, 100.0)
    for _ in range(10):  # saturated: as many rows as the limit lets in, no more throughput
        t = _window(limit, int(limit.limit()), 1000, t)
    # 20 rows fall in the bucket above 16's; had they fallen in 16's, each window would have moved
    # the knee (and the limit) up by 0.3 of the gap, to ~22.6 after ten.
    assert limit.knee() == pytest.approx(16) and limit.limit() == pytest.approx(20)


def test_until_a_ticket_is_due_its_rows_are_anyones(clock):
    door = _door(max_delay_s=0.1, ticket_grace_s=0.1)
    with door.admit(4):
        clock[0] += 0.2  # 0.05 s a row: the delay bound lets 2 rows in
    with door.admit(2):
        with pytest.raises(QueueFull) as refused:
            door.check_door(ticket=b"ask")
    assert refused.value.retry_after_s == pytest.approx(0.05)
    # Its holder waits outside: the room is not kept for it meanwhile (the door is idle) ...
    door.check_door()
    clock[0] += 0.05
    # ... but from its due time its row counts ahead of others: its row and one more take longer
    # than the bound (the rows answered at once pulled the estimate to 65 ms a row with its spread).
    with pytest.raises(QueueFull, match="1 held.*130 ms"):
        door.check_door()
    door.release(door.hold_at_door(ticket=str(refused.value.ticket).encode()))  # its holder gets in
    assert not door._tickets


@pytest.mark.parametrize("tickets", [True, False])
def test_tickets_let_refused_clients_in_in_the_order_they_were_refused(clock, tickets):
    door = Admission("reward", max_rows=1024, max_delay_s=0.1, metrics=ServiceMetrics(), batch_rows=32, adaptive=True, ticket_grace_s=0.1)
    # 16 clients of 8 rows, each retrying when its 503 says, on a service that 64 rows fill (1,000
    # rows a second): the door lets ~100 rows in, so 3-4 clients stand outside at any time. Served
    # in turn, each request takes 16 x 8 / 1,000 = 128 ms from its first try to its answer.
    fill = lambda rows: 1000 * min(rows, 64) / 64  # noqa: E731
    _closed_loop(door, clock, 16, 5.0, rows=8, throughput=fill)
    waited: list[tuple[int, float]] = []
    _, rate = _closed_loop(door, clock, 16, 20.0, rows=8, throughput=fill, tickets=tickets, waited=waited)
    answers = [sum(1 for client, _ in waited if client == k) for k in range(16)]
    seconds = sorted(s for _, s in waited)
    assert rate == pytest.approx(1000, rel=0.03)
    if tickets:
        # Every client gets its turn: 20 s / 128 ms = 156 answers each, none waiting much longer.
        assert min(answers) >= 0.95 * 20 / 0.128 and max(answers) <= 1.05 * 20 / 0.128
        assert seconds[int(0.99 * len(seconds))] <= 1.1 * 0.128
    else:
        # The control: an answered client sends again at once and takes the room that a refused one
        # was told would be free, so the clients refused once are refused for good.
        assert min(answers) == 0
