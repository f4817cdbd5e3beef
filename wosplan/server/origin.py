"""Requests a browser sends on behalf of another site are refused.

A web page of any site can make the browser it runs in send a POST to ``127.0.0.1:8080`` (a
"simple" cross-site request needs no CORS preflight, and every body is read as JSON) or open a
WebSocket to it: without a token, any page the operator opens could move the robots. A browser
names the page's origin in the ``Origin`` header; clients outside a browser (curl, the SDKs,
scripts) send none. So:

* a POST (any method but GET, HEAD and OPTIONS) or a WebSocket handshake that carries an
  ``Origin`` other than the daemon's own (the ``Host`` it was reached by, ``http`` or ``https``:
  its dashboard, also behind a proxy that ends TLS) or one of ``allow_origins`` is refused with
  403 ``forbidden``;
* without a token, a request to ``/v1`` or ``/metrics`` or a WebSocket handshake whose ``Host``
  is not a loopback name (``localhost``, ``127.x.y.z``,
  ``[::1]``) is refused the same way: a site that points its own name at 127.0.0.1 (DNS
  rebinding) has its page count as same-origin, and only the name it used gives it away. With a
  token the daemon may sit behind any name; the token guards it.

Reading with GET needs no Origin check: the browser does not let the other site's page see the
answer (the daemon sends no CORS headers).
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable

from starlette.types import ASGIApp, Receive, Scope, Send

from wosplan.errors import ForbiddenError
from wosplan.server.auth import header, is_protected
from wosplan.server.errors import error_response

__all__ = ["OriginGuard", "OriginMiddleware"]

_SAFE = frozenset({"GET", "HEAD", "OPTIONS"})


def _loopback(host: str) -> bool:
    """Whether a ``Host`` header value (name or address, with or without a port) is loopback."""
    if host.startswith("["):  # [::1]:8080
        name = host[1 : host.find("]")] if "]" in host else host[1:]
    else:
        name = host.rsplit(":", 1)[0] if host.count(":") == 1 else host
    name = name.lower().rstrip(".")
    if name == "localhost" or name.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


class OriginGuard:
    """The checks of the module's docstring, for one daemon (its token and allowed origins)."""

    def __init__(self, token: str | None, allow_origins: Iterable[str] = ()) -> None:
        self.token = token
        self.allow_origins = frozenset(o.rstrip("/").lower() for o in allow_origins)

    def check(self, scope: Scope) -> ForbiddenError | None:
        """The refusal for this HTTP request or WebSocket handshake, or None."""
        host = header(scope, b"host") or ""
        guarded = scope["type"] == "websocket" or is_protected(scope.get("path", ""))
        if self.token is None and guarded and not _loopback(host):
            return ForbiddenError(
                f"this daemon has no token, so it answers only requests addressed to a loopback name "
                f"(localhost, 127.0.0.1, [::1]), not Host {host[:80]!r}: a site that points its own "
                "name at this machine would otherwise reach it from a browser. Use a loopback name, "
                "or set a token",
                host=host[:80],
            )
        if scope["type"] == "http" and scope.get("method", "GET") in _SAFE:
            return None
        origin = header(scope, b"origin")
        if origin is None:
            return None  # not a browser
        # the daemon's own pages: the name and port it was reached by, either scheme (a proxy that
        # ends TLS in front of it forwards plain HTTP)
        own = host.lower()
        given = origin.rstrip("/").lower()
        if given.partition("://")[2] == own or given in self.allow_origins:
            return None
        return ForbiddenError(
            f"the request was sent by a browser for a page of {origin[:80]!r}, not by this daemon's own "
            f"pages (at {own}): any site could make a browser send it, so it is refused. A client "
            "outside a browser sends no Origin; allow a page's origin with --allow-origin",
            origin=origin[:80],
        )


class OriginMiddleware:
    """Pure-ASGI: :class:`OriginGuard` in front of every HTTP request (the WebSocket's route checks
    its handshake itself, to answer with the ASGI denial response)."""

    def __init__(self, app: ASGIApp, guard: OriginGuard) -> None:
        self.app = app
        self.guard = guard

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and (exc := self.guard.check(scope)) is not None:
            await error_response(exc)(scope, receive, send)
            return
        await self.app(scope, receive, send)
