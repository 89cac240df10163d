"""Optional bearer-token auth: off unless an API key is configured; the liveness paths stay open."""

from __future__ import annotations

import hmac

from starlette.requests import Request
from starlette.types import ASGIApp, Receive, Scope, Send

from services.common.errors import error_response

# Liveness probes carry no credentials; /v2/health/live is the Open Inference Protocol's /healthz.
OPEN_PATHS = frozenset({"/healthz", "/v2/health/live"})


class BearerAuth:
    """401 unless ``Authorization: Bearer <api_key>``, for every path outside OPEN_PATHS. Plain ASGI
    (not BaseHTTPMiddleware, which costs every request a task and a stream hand-off)."""

    def __init__(self, app: ASGIApp, api_key: str) -> None:
        self.app = app
        self._expected = f"Bearer {api_key}".encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in OPEN_PATHS:
            return await self.app(scope, receive, send)
        request = Request(scope)
        given = request.headers.get("authorization", "").encode()
        # Constant-time comparison so the key cannot be guessed byte by byte from timings.
        if hmac.compare_digest(given, self._expected):
            return await self.app(scope, receive, send)
        message = "missing Authorization header: this service needs 'Authorization: Bearer <api key>'" if not given else "wrong API key in the Authorization header"
        await error_response(request, 401, message, {"WWW-Authenticate": "Bearer"})(scope, receive, send)
