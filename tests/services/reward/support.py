"""What the reward service's API tests share: settings for an app under test, the app served, and its /metrics read."""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager

import httpx

from flowdance_client import RewardClient
from services.common.server import ServerThread
from services.reward.app import create_app
from services.reward.settings import RewardSettings

BODY_LIMIT = 2**20


def settings_for(model_dir, **overrides) -> RewardSettings:
    # Batching, not admission, is under test here: a delay bound or a learnt row limit would turn away
    # clients on a busy machine.
    base = dict(model_dir=model_dir, max_batch=16, max_wait_ms=30.0, max_body_bytes=BODY_LIMIT, ort_intra_op_threads=1, log_level="warning",
                max_delay_ms=600_000.0, adaptive_limit=False)
    return RewardSettings(**{**base, **overrides})


@contextmanager
def ready_server(settings: RewardSettings) -> Iterator[ServerThread]:
    """The reward service with ``settings`` on loopback, once it has warmed up."""
    with ServerThread(create_app(settings)) as running:
        with RewardClient(running.url) as client:
            client.wait_ready(60)
        yield running


def metric(url: str, name: str, **labels: str) -> float:
    """The value of the Prometheus sample ``name{labels}`` in ``url``'s /metrics, 0 when absent."""
    text = httpx.get(f"{url}/metrics").text
    selector = ",".join(f'{k}="{v}"' for k, v in labels.items())
    pattern = rf"^{re.escape(name)}\{{{re.escape(selector)}\}} ([0-9.e+-]+)$" if labels else rf"^{re.escape(name)} ([0-9.e+-]+)$"
    match = re.search(pattern, text, re.MULTILINE)
    return float(match.group(1)) if match else 0.0


def without_websockets(app):
    """``app`` as a service from before its WebSocket endpoints: a handshake is closed unaccepted,
    as Starlette does for a WebSocket path it has no route for, and uvicorn answers it 403."""

    async def older_service(scope, receive, send):
        if scope["type"] == "websocket":
            await receive()
            return await send({"type": "websocket.close", "code": 1000})
        return await app(scope, receive, send)

    return older_service
