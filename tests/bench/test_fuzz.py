"""The fuzzer of bench/fuzz.py, smaller and bounded in time, against both services as their own
processes: no answer >= 500, no crash, every answer documented in the OpenAPI document, and
issue 20's hand-made cases all 4xx (or 200 for the documents)."""

from __future__ import annotations

import httpx
import pytest

from bench.common import ServiceProcess
from bench.fuzz import Request, fuzz, problems_of, run_hostile

EXAMPLES = 250  # ~10-25 s per service on the shared 2-core machine; derandomized, so the same every run


@pytest.fixture(scope="module")
def services(model_dir, tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    env = {"FLOWDANCE_CACHE_DIR": str(folder / "cache"), "OMP_NUM_THREADS": "1"}
    reward = ServiceProcess("services.reward", {"model_dir": str(model_dir), "ort_intra_op_threads": 1, "track_store": str(folder / "store")}, folder / "reward.log", env)
    flow = ServiceProcess("services.flow", {}, folder / "flow.log", env)
    with reward as reward_url, flow as flow_url:
        yield {"reward": (reward_url, reward), "flow": (flow_url, flow)}


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    from dance.reward import export

    out = tmp_path_factory.mktemp("model")
    assert export.main(["--config", "small", "--untrained", "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("service", ["reward", "flow"])
def test_fuzzed_requests_get_no_5xx_no_crash_and_only_documented_answers(services, service):
    url, process = services[service]
    alive = lambda: process._process.poll() is None  # noqa: E731
    tally = fuzz(url, EXAMPLES, alive)
    assert tally.requests == EXAMPLES and tally.crashes == 0 and alive()
    assert not tally.problems, tally.problems[:10]
    assert all(status < 500 for status in tally.by_status)
    # The drawn requests reach the models, not only the validation.
    assert tally.by_status[200] >= EXAMPLES // 20 and tally.by_status[422] >= EXAMPLES // 5, tally.by_status


@pytest.mark.parametrize("service", ["reward", "flow"])
def test_the_hand_made_cases_of_issue_20_are_4xx(services, service):
    url, process = services[service]
    rows = run_hostile(url, service, lambda: process._process.poll() is None)
    for case, status, answer in rows:
        expected = 200 if case in ("openapi", "readyz", "metrics") else (400, 422)
        assert status == expected if isinstance(expected, int) else status in expected, (case, status, answer)


def test_the_checker_flags_what_the_document_does_not_promise():
    spec = {"paths": {"/x": {"get": {"responses": {"200": {"content": {"application/json": {}}}, "404": {"content": {"application/json": {}}}}}}}}
    request = Request("GET", "/x")
    assert problems_of(spec, request, httpx.Response(200, json={})) == []
    assert problems_of(spec, request, httpx.Response(404, json={"status": 404, "message": "no"})) == []
    assert any("HTTP 500" in p for p in problems_of(spec, request, httpx.Response(500, json={"status": 500, "message": "x"})))
    assert any("not documented" in p for p in problems_of(spec, request, httpx.Response(418, json={})))
    assert any("answered text/html" in p for p in problems_of(spec, request, httpx.Response(200, text="<p>", headers={"content-type": "text/html"})))
    assert any("not a flowdance.Error" in p for p in problems_of(spec, request, httpx.Response(404, json={"detail": "no"})))
