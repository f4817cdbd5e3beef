"""Bearer-token auth: with a token, every ``/v1`` route and ``/metrics`` need it; ``/healthz`` never.

HTTP: ``Authorization: Bearer TOKEN``, else 401 ``unauthorized`` (nothing else is revealed: the
check runs before routing, body parsing or any robot access). The WebSocket takes that header or
``?token=TOKEN``; :func:`websocket_authorized` is its check (see :mod:`wosplan.server.ws`).
Tokens are compared with :func:`hmac.compare_digest`.
"""

from __future__ import annotations

import hmac
from urllib.parse import parse_qs

from starlette.types import ASGIApp, Receive, Scope, Send

from wosplan.errors import UnauthorizedError
from wosplan.server.errors import error_body

__all__ = [
    "AuthMiddleware",
    "header",
    "is_protected",
    "token_matches",
    "unauthorized",
    "websocket_authorized",
]


def is_protected(path: str) -> bool:
    """True for the paths a configured token guards: ``/v1...`` and ``/metrics``."""
    return path == "/v1" or path.startswith("/v1/") or path == "/metrics"


def token_matches(expected: str, given: str | None) -> bool:
    """Constant-time comparison of the configured token with a presented one."""
    if given is None:
        return False
    return hmac.compare_digest(expected.encode(), given.encode())


def header(scope: Scope, name: bytes) -> str | None:
    """The first value of the header ``name`` (lower case) of an ASGI scope, stripped; None without."""
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1").strip()
    return None


def _bearer(scope: Scope) -> str | None:
    text = header(scope, b"authorization")
    if text is None:
        return None
    scheme, _, cred = text.partition(" ")
    return cred.strip() if scheme.lower() == "bearer" else None


def unauthorized() -> UnauthorizedError:
    """The error for a missing or wrong token (the same for both: nothing to probe)."""
    return UnauthorizedError(
        "the token is missing or wrong: this daemon needs its token in the header "
        "'Authorization: Bearer TOKEN' (the WebSocket also accepts ?token=TOKEN)"
    )


def websocket_authorized(scope: Scope, token: str | None) -> bool:
    """Whether a WebSocket handshake carries the token (header or ``?token=``); True without one."""
    if token is None:
        return True
    if token_matches(token, _bearer(scope)):
        return True
    qs = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    given = qs.get("token", [None])[-1]
    return token_matches(token, given)


class AuthMiddleware:
    """Pure-ASGI HTTP auth in front of everything (WebSockets are checked by their route)."""

    def __init__(self, app: ASGIApp, token: str) -> None:
        self.app = app
        self.token = token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] == "http"
            and is_protected(scope["path"])
            and not token_matches(self.token, _bearer(scope))
        ):
            body = error_body(unauthorized())
            await send(
                {
                    "type": "http.response.start",
                    "status": 401,
                    "headers": [
                        (b"content-type", b"application/json"),
                        (b"content-length", str(len(body)).encode()),
                        (b"www-authenticate", b'Bearer realm="wosplan"'),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": body})
            return
        await self.app(scope, receive, send)
