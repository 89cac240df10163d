"""Optional bearer-token auth: off unless an API key is configured; the liveness paths stay open."""

from __future__ import annotations

import hmac

from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocket

from services.common.errors import error_response

# Probes carry no credentials; /v2/health/* are the Open Inference Protocol's /healthz and /readyz.
LIVENESS_PATHS = frozenset({"/healthz", "/v2/health/live"})
READINESS_PATHS = frozenset({"/readyz", "/v2/health/ready"})


def open_paths(open_probes: bool) -> frozenset[str]:
    """The paths that need no API key: liveness always, readiness too with ``open_probes``."""
    return LIVENESS_PATHS | READINESS_PATHS if open_probes else LIVENESS_PATHS


class BearerAuth:
    """401 unless ``Authorization: Bearer <api_key>``, for every path outside ``open_paths``. Plain
    ASGI (not BaseHTTPMiddleware, which costs every request a task and a stream hand-off)."""

    def __init__(self, app: ASGIApp, api_key: str, open_paths: frozenset[str] = LIVENESS_PATHS) -> None:
        self.app = app
        self._open = open_paths
        self._expected = f"Bearer {api_key}".encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or scope["path"] in self._open:
            return await self.app(scope, receive, send)
        connection = HTTPConnection(scope)
        given = connection.headers.get("authorization", "").encode()
        # Constant-time comparison so the key cannot be guessed byte by byte from timings.
        if hmac.compare_digest(given, self._expected):
            return await self.app(scope, receive, send)
        message = "missing Authorization header: this service needs 'Authorization: Bearer <api key>'" if not given else "wrong API key in the Authorization header"
        refusal = error_response(connection, 401, message, {"WWW-Authenticate": "Bearer"})
        if scope["type"] == "http":
            return await refusal(scope, receive, send)
        # A WebSocket handshake is refused with the same 401 where the server can send an HTTP
        # answer to it (uvicorn can), else closed before it is accepted (clients see a 403).
        socket = WebSocket(scope, receive, send)
        if "websocket.http.response" in scope.get("extensions", {}):
            await socket.send_denial_response(refusal)
        else:
            await socket.close(code=1008, reason=message[:120])
