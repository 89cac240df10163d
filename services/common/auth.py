"""Optional bearer-token auth: off unless an API key is configured; /healthz stays open."""

from __future__ import annotations

import hmac

from starlette.middleware.base import BaseHTTPMiddleware, RequestResponseEndpoint
from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp

from services.common.errors import error_response

OPEN_PATHS = frozenset({"/healthz"})


class BearerAuth(BaseHTTPMiddleware):
    """401 unless ``Authorization: Bearer <api_key>``, for every path outside OPEN_PATHS."""

    def __init__(self, app: ASGIApp, api_key: str) -> None:
        super().__init__(app)
        self._expected = f"Bearer {api_key}".encode()

    async def dispatch(self, request: Request, call_next: RequestResponseEndpoint) -> Response:
        if request.url.path in OPEN_PATHS:
            return await call_next(request)
        given = request.headers.get("authorization", "").encode()
        # Constant-time comparison so the key cannot be guessed byte by byte from timings.
        if not hmac.compare_digest(given, self._expected):
            message = (
                "missing Authorization header: this service needs 'Authorization: Bearer <api key>'"
                if not given
                else "wrong API key in the Authorization header"
            )
            return error_response(request, 401, message, {"WWW-Authenticate": "Bearer"})
        return await call_next(request)
