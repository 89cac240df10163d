"""The shared service skeleton over real HTTP: an unexpected error is a counted 500 that leaves the
client's keep-alive connection open, and the door refuses before routing."""

from contextlib import asynccontextmanager

import httpx
from fastapi import Request

from flowdance_client.proto import common_pb2
from services.common.admission import Admission
from services.common.app import service_app
from services.common.server import ServerThread
from services.common.settings import ServiceSettings


def _app():
    @asynccontextmanager
    async def lifespan(app):
        app.state.readiness.set_ready("test")
        yield

    app = service_app(title="t", description="t", settings=ServiceSettings(log_level="critical"), lifespan=lifespan, messages=[common_pb2.Error])

    @app.post("/boom")
    async def boom(request: Request):
        raise RuntimeError("a bug")

    @app.post("/guarded")
    async def guarded(request: Request):
        return {"read": len(await request.body())}

    return app


def test_an_unhandled_error_is_a_500_on_a_connection_that_stays_open():
    with ServerThread(_app()) as server, httpx.Client(base_url=server.url) as http:
        answer = http.post("/boom")
        assert answer.status_code == 500 and "internal error" in answer.json()["message"]
        assert answer.headers.get("connection") != "close"
        assert http.get("/healthz").status_code == 200  # the same pooled connection
        assert len(http._transport._pool.connections) == 1
        metrics = http.get("/metrics").text
        assert 'flowdance_request_failures_total{endpoint="/boom",status="500"} 1.0' in metrics


def test_the_door_refuses_a_full_admission_before_the_handler_and_lets_others_through():
    app = _app()
    with ServerThread(app) as server, httpx.Client(base_url=server.url) as http:
        admission = Admission("guarded", max_rows=1, max_delay_s=1.0, metrics=app.state.metrics)
        app.state.doors["/guarded"] = admission
        assert http.post("/guarded", content=b"abc").json() == {"read": 3}  # idle: open
        with admission.admit(1):  # one row in flight fills max_rows
            refused = http.post("/guarded", content=b"abc")
            assert refused.status_code == 503 and refused.headers["retry-after"] == "1"
            assert "guarded queue is full (1 rows admitted, limit 1" in refused.json()["message"]
            assert http.get("/healthz").status_code == 200  # GETs and other paths are not guarded
        assert http.post("/guarded", content=b"abcd").json() == {"read": 4}
