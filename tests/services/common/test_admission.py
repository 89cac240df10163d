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
