"""Error answers: every one is ``{"error": {"code", "message", "details"}}``, never a traceback.

* :class:`~wosplan.errors.WosplanError` → the status of its class in :data:`HTTP_STATUS` (the
  nearest base class listed) and ``to_dict()``.
* FastAPI's ``RequestValidationError`` → 422 ``invalid_request`` naming the field and what is
  accepted; malformed JSON → 400 ``invalid_request``.
* Starlette HTTP errors (unknown route 404, wrong method 405) → the same shape, codes
  ``not_found`` / ``method_not_allowed`` (extensions).
* :class:`BodyLimitMiddleware`: a body over the cap → 413 ``payload_too_large``, from the
  ``Content-Length`` header before reading and by counting streamed (chunked) bytes.
* :class:`CatchAllMiddleware`: any other exception → 500 ``internal``, logged once.
"""

from __future__ import annotations

import logging
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from wosplan.errors import (
    ClockModeError,
    DriverError,
    ForbiddenError,
    KinematicsError,
    LockstepFailedError,
    LockstepTimeoutError,
    NoGripperError,
    PayloadTooLargeError,
    PlanningError,
    RequestCancelledError,
    RobotFaultError,
    SolverError,
    TooManyConnectionsError,
    UnauthorizedError,
    UnknownMotionError,
    UnknownRobotError,
    ValidationError,
    WosplanError,
)
from wosplan.server.schemas import validation_error

__all__ = [
    "BodyLimitMiddleware",
    "CatchAllMiddleware",
    "ResponseTracker",
    "error_body",
    "error_response",
    "http_status",
    "install_handlers",
]

log = logging.getLogger("wosplan.server")

JSON_TYPE = "application/json"


HTTP_STATUS: dict[type[WosplanError], int] = {
    WosplanError: 500,
    ValidationError: 422,
    ClockModeError: 409,
    PayloadTooLargeError: 413,
    UnknownRobotError: 404,
    UnknownMotionError: 404,
    KinematicsError: 422,
    PlanningError: 422,
    SolverError: 500,
    RequestCancelledError: 409,
    RobotFaultError: 409,
    NoGripperError: 409,
    UnauthorizedError: 401,
    ForbiddenError: 403,
    TooManyConnectionsError: 503,
    DriverError: 409,
    LockstepFailedError: 500,
    LockstepTimeoutError: 503,
}
"""The HTTP status of each error class; a class not listed answers with its nearest listed base's."""

_STATUS_OF: dict[type, int] = {}


def http_status(exc: WosplanError) -> int:
    """The HTTP status ``exc`` answers with (:data:`HTTP_STATUS`, looked up once per class)."""
    cls = type(exc)
    status = _STATUS_OF.get(cls)
    if status is None:
        status = next((HTTP_STATUS[c] for c in cls.__mro__ if c in HTTP_STATUS), 500)
        _STATUS_OF[cls] = status
    return status


def error_body(exc: WosplanError) -> bytes:
    """The serialised ``{"error": {...}}`` body of ``exc``."""
    return orjson.dumps({"error": exc.to_dict()}, option=orjson.OPT_SERIALIZE_NUMPY)


def error_response(
    exc: WosplanError, status: int | None = None, headers: dict[str, str] | None = None
) -> Response:
    """The HTTP answer for ``exc`` (status defaults to :func:`http_status`)."""
    return Response(
        error_body(exc), status_code=status or _status(exc), media_type=JSON_TYPE, headers=headers
    )


class _HTTPError(WosplanError):
    """A routing error of the HTTP layer itself (404 no route, 405, ...), with its own status."""

    def __init__(self, code: str, status: int, message: str, **details: Any) -> None:
        super().__init__(message, **details)
        self.code = code
        self.status = status


def _status(exc: WosplanError) -> int:
    return exc.status if isinstance(exc, _HTTPError) else http_status(exc)


async def _send_error(
    send: Send, exc: WosplanError, status: int | None = None, headers: list[tuple[bytes, bytes]] | None = None
) -> None:
    body = error_body(exc)
    await send(
        {
            "type": "http.response.start",
            "status": status or _status(exc),
            "headers": [
                (b"content-type", JSON_TYPE.encode()),
                (b"content-length", str(len(body)).encode()),
                *(headers or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def install_handlers(app: FastAPI) -> None:
    """Register the exception handlers on ``app``."""

    async def on_wosplan(req: Request, exc: Exception) -> Response:
        assert isinstance(exc, WosplanError)
        info = req.scope.get("wosplan")
        if info is not None:  # the access log's outcome: the precise error code
            info["outcome"] = exc.code
        return error_response(exc)

    async def on_validation(_req: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestValidationError)
        errors = list(exc.errors())
        if any(e.get("type") == "json_invalid" for e in errors):
            ctx = errors[0].get("ctx") or {}
            # (the parser reads UTF-16 and UTF-32 too, by their first bytes: bytes that are not
            # UTF-8 can end here as well as in on_http)
            err = ValidationError(
                f"the body is not valid JSON in UTF-8 ({ctx.get('error', 'parse error')}); send one "
                "JSON object, UTF-8 encoded (Content-Type: application/json), as documented in "
                "docs/api.md",
                field="body",
            )
            return error_response(err, 400)
        clean = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in errors]
        return error_response(validation_error(clean, "body"), 422)

    async def on_http(req: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        if isinstance(exc.__cause__, WosplanError):  # e.g. the body cap hit while FastAPI read the body
            return error_response(exc.__cause__)
        if exc.status_code == 404:
            err = _HTTPError(
                "not_found",
                404,
                f"no route {req.method} {req.url.path}; see /openapi.json and docs/api.md for the routes",
                path=req.url.path,
            )
        elif exc.status_code == 405:
            err = _HTTPError(
                "method_not_allowed", 405, f"{req.method} is not allowed on {req.url.path}", path=req.url.path
            )
        elif exc.status_code == 400:
            # FastAPI turns a body it cannot decode (not UTF-8, not JSON) into a bare 400
            err = _HTTPError(
                "invalid_request",
                400,
                "the body could not be read as JSON text (UTF-8); send a JSON object as the contract "
                f"describes ({exc.detail})",
            )
        else:
            err = _HTTPError("http_error", exc.status_code, str(exc.detail))
        return error_response(err, headers=getattr(exc, "headers", None))

    app.add_exception_handler(WosplanError, on_wosplan)
    app.add_exception_handler(RequestValidationError, on_validation)
    app.add_exception_handler(StarletteHTTPException, on_http)


class ResponseTracker:
    """An ASGI ``send`` wrapper that remembers the response status (None until it starts)."""

    def __init__(self, send: Send) -> None:
        self.send = send
        self.status: int | None = None

    async def __call__(self, message: Message) -> None:
        if message["type"] == "http.response.start":
            self.status = message["status"]
        await self.send(message)


class BodyLimitMiddleware:
    """Refuse HTTP bodies over ``max_bytes`` with 413 ``payload_too_large`` (pure ASGI).

    A ``Content-Length`` above the cap is refused before anything is read; a body without one
    (chunked) is counted as it streams and refused as soon as it passes the cap. Every body is
    JSON in this API, whatever its ``Content-Type`` says (``curl -d`` sends a form type): the header
    is normalised to ``application/json`` so that a body is always parsed and validated as JSON.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    def _too_large(self, n: int | None) -> PayloadTooLargeError:
        got = "more" if n is None else f"{n} bytes, more"
        return PayloadTooLargeError(
            f"the body is {got} than the cap of {self.max_bytes} bytes; send a smaller request "
            "(fewer waypoints) or raise --max-body-bytes",
            cap=self.max_bytes,
            size=n,
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = scope.get("headers", ())
        if scope.get("method") in ("POST", "PUT", "PATCH"):
            headers = [(n, v) for n, v in headers if n != b"content-type"]
            headers.append((b"content-type", b"application/json"))
            scope["headers"] = headers  # in place: outer middleware reads the route from this scope
        for name, value in headers:
            if name == b"content-length":
                try:
                    n = int(value)
                except ValueError:
                    await _send_error(
                        send, ValidationError("Content-Length is not an integer", field="content-length"), 400
                    )
                    return
                if n > self.max_bytes:
                    await _send_error(send, self._too_large(n))
                    return
                break
        seen = 0
        cap = self.max_bytes
        tracker = ResponseTracker(send)

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > cap:
                    raise self._too_large(None)
            return message

        try:
            await self.app(scope, counting_receive, tracker)
        except PayloadTooLargeError as exc:  # raised outside a route (no handler caught it)
            if tracker.status is None:
                await _send_error(send, exc)


class CatchAllMiddleware:
    """Answer any unexpected exception with 500 ``internal`` and log it exactly once."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        tracker = ResponseTracker(send)
        try:
            await self.app(scope, receive, tracker)
        except Exception:
            log.exception("unexpected error in %s %s", scope.get("method"), scope.get("path"))
            if tracker.status is None:
                await _send_error(
                    send,
                    WosplanError("internal error; the daemon logged it. The request may be retried"),
                    500,
                )
