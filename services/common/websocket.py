"""An HTTP endpoint's requests over one WebSocket: a message each way per request.

A client that calls an endpoint once per simulator step pays an HTTP request's parsing, headers
and middleware on both ends each time; a message on an open connection costs less (bench.reward_load).
"""

from __future__ import annotations

import json
import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import WebSocket, WebSocketDisconnect

from flowdance_client import codec
from services.common.admission import retry_after_ms
from services.common.app import check_ready
from services.common.batcher import QueueFull
from services.common.errors import ApiError, log

# (app, the message's bytes, its media type) -> the answer's bytes in that media type; raises
# ApiError (or QueueFull) for what the HTTP endpoint would have answered instead.
Handler = Callable[[Any, bytes, str], Awaitable[bytes]]


async def serve_messages(websocket: WebSocket, path: str, handle: Handler) -> None:
    """Answers each message of ``websocket`` with ``handle``, in order, until the client leaves.
    Binary messages are protobuf, text messages JSON, and so is each answer; an error is a text
    message ``{"error": {"status", "message"[, "retry_after_ms"]}}`` with the status the HTTP
    endpoint would have answered, and the connection stays open after it. Readiness and the body
    limit are checked for every message, as for every HTTP request; each message is counted in the
    service's metrics as a request of ``path`` with method WS."""
    await websocket.accept()
    app = websocket.app
    settings = app.state.settings
    metrics = app.state.metrics
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        started = time.perf_counter()
        body, media = (message["bytes"], codec.PROTOBUF) if message.get("bytes") is not None else (message.get("text", "").encode(), codec.JSON)
        try:
            check_ready(app)
            if len(body) > settings.max_body_bytes:
                raise ApiError(413, f"message of {len(body)} bytes is over the limit of {settings.max_body_bytes} bytes")
            reply = await handle(app, body, media)
        except ApiError as exc:
            status, error = exc.status, {"status": exc.status, "message": exc.message}
            if exc.status == 503:
                error["retry_after_ms"] = 1000 * settings.retry_after_s
        except QueueFull as exc:
            status, error = 503, {"status": 503, "message": f"busy, retry later: {exc}"}
            error["retry_after_ms"] = retry_after_ms(exc.retry_after_s, settings.retry_after_s) if exc.retry_after_s is not None else 1000 * settings.retry_after_s
        except Exception:
            # As services.common.metrics answers an HTTP request that raised: a logged 500, and the
            # connection stays usable.
            log.exception("unhandled error on a %s message", path)
            status, error = 500, {"status": 500, "message": "internal error (the service log has the details); please report it"}
        else:
            status, error = 200, None
        try:
            if error is not None:
                await websocket.send_text(json.dumps({"error": error}))
            elif media == codec.PROTOBUF:
                await websocket.send_bytes(reply)
            else:
                await websocket.send_text(reply.decode())
        except WebSocketDisconnect:
            return  # the client left before its answer (a trainer stopped): nothing to tell anyone
        finally:
            metrics.answered(path, "WS", status, time.perf_counter() - started)
