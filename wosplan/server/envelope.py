"""The request envelope shared by the WebSocket ``/v1/ws`` and the MQTT bridge.

Both transports carry the same requests (``{"id", "type", "payload"}``; the robot from the frame
or the topic) and the same replies (``{"id", "ok": true, "result"}`` or ``{"id", "ok": false,
"error"}``); this module holds what they share so a request runs the same way on either.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from typing import Any

import orjson

from wosplan.errors import ValidationError, WosplanError
from wosplan.server.errors import error_body
from wosplan.server.schemas import (
    EmptyBody,
    GripperBody,
    MoveCartesianBody,
    MoveJointBody,
    SubscribeBody,
    UnsubscribeBody,
)

__all__ = ["BODIES", "MOTION_TYPES", "after_lane", "dumps", "err_frame", "load_object", "ok_frame"]

#: The payload model of each request type.
BODIES: dict[str, type[Any]] = {
    "rt-move-cartesian": MoveCartesianBody,
    "rt-move-joint": MoveJointBody,
    "gripper": GripperBody,
    "stop": EmptyBody,
    "get-state": EmptyBody,
    "subscribe": SubscribeBody,
    "unsubscribe": UnsubscribeBody,
}

#: The request types that go to :meth:`Daemon.submit` (the robot's planning or gripper thread).
MOTION_TYPES = frozenset(("rt-move-cartesian", "rt-move-joint", "stop", "gripper"))


def dumps(obj: Any) -> bytes:
    """JSON bytes (numpy values serialised natively)."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def ok_frame(rid: Any, result: Any) -> bytes:
    """``{"id", "ok": true, "result"}``; ``result`` may be already serialised bytes (state)."""
    if isinstance(result, bytes):
        return b'{"id":' + dumps(rid) + b',"ok":true,"result":' + result + b"}"
    return dumps({"id": rid, "ok": True, "result": result})


def err_frame(rid: Any, exc: WosplanError) -> bytes:
    """``{"id", "ok": false, "error": {"code", "message", "details"}}``."""
    return b'{"id":' + dumps(rid) + b',"ok":false,' + error_body(exc)[1:]


def load_object(data: str | bytes, what: str, shape: str) -> dict[str, Any]:
    """``data`` parsed as one JSON object; else the contract's ``invalid_request`` naming ``what``
    (``frame``, ``message``) and the ``shape`` a request has."""
    try:
        req = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise ValidationError(
            f"the {what} is not valid JSON ({exc}); send {shape} as one JSON object (NaN and Infinity "
            "are not JSON)",
            field=what,
        ) from None
    if not isinstance(req, dict):
        raise ValidationError(
            f"the {what} must be a JSON object {shape}, got {type(req).__name__}",
            field=what,
        )
    return req


async def after_lane(prev: Any, step: Callable[[], Coroutine[Any, Any, None]], work: Any = None) -> None:
    """Run ``step()`` once ``prev`` (the lane's previous request) is done; the coroutine is made
    only then, so a lane cancelled while waiting leaves none unawaited. On cancel, ``work`` (the
    robot operation's future) is cancelled too, so its outcome is not left unretrieved."""
    try:
        if prev is not None and not prev.done():
            await asyncio.wait((prev,))
        await step()
    except asyncio.CancelledError:
        if isinstance(work, asyncio.Future):
            work.cancel()
        raise
