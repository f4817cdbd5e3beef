"""The FastAPI application: HTTP routes of the wire contract, its extensions, and the lifespan.

Real-time discipline: the event loop only parses, routes and serialises. Every planning call
(moves, stop, reset) runs on the robot's single planning thread (``svc.executor``), so one robot's
requests are planned one at a time in arrival order and a slow plan never blocks other clients;
gripper commands run on a per-robot gripper thread so they never block arm planning; traces and
the lockstep clock controls run on their own small executors. Dispatcher threads only ever reach
the loop through ``loop.call_soon_threadsafe`` (motion events), never wait on it.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import sys
import time
from collections.abc import AsyncIterator, Callable, Iterable
from contextlib import asynccontextmanager
from typing import Any, ClassVar

from fastapi import APIRouter, FastAPI, Query, Request
from fastapi.routing import APIRoute
from starlette.responses import Response
from starlette.routing import Mount
from starlette.types import ASGIApp, Receive, Scope, Send

from wosplan.errors import ClockModeError, UnknownMotionError
from wosplan.server import ws as ws_module
from wosplan.server.auth import AuthMiddleware
from wosplan.server.config import MAX_STATE_FRAMES, MAX_WS_CONNECTIONS
from wosplan.server.daemon import Daemon, dumps, json_response
from wosplan.server.docs import install_docs
from wosplan.server.errors import (
    JSON_TYPE,
    BodyLimitMiddleware,
    CatchAllMiddleware,
    ResponseTracker,
    _HTTPError,
    install_handlers,
)
from wosplan.server.logs import dropped_records
from wosplan.server.metrics import CONTENT_TYPE, render
from wosplan.server.origin import OriginGuard, OriginMiddleware
from wosplan.server.schemas import (
    AdvanceBody,
    EmptyBody,
    ErrorBody,
    GripperBody,
    MotionInfo,
    MoveAnswer,
    MoveCartesianBody,
    MoveJointBody,
    RobotsAnswer,
    RobotState,
    SimAnswer,
    TraceAnswer,
)
from wosplan.server.timeouts import timed_out_connections
from wosplan.server.ui import install as install_dashboard
from wosplan.server.wire import motion_answer
from wosplan.service.cell import CellService

__all__ = ["ClockModeError", "Daemon", "UnknownMotionError", "create_app", "ws_max_size_for"]

log = logging.getLogger("wosplan.server")


def ws_max_size_for(max_body_bytes: int) -> int:
    """uvicorn's ``ws_max_size`` for a frame cap [bytes]: room above the cap so that an oversized
    frame reaches the app and gets a ``payload_too_large`` reply (frames above this close with 1009)."""
    return 4 * int(max_body_bytes) + 65536


class AccessLogMiddleware:
    """One structured log line and one counter per HTTP request (robot, type, outcome, timings).

    Routes and error handlers leave the outcome and the result in ``scope["wosplan"]``.
    """

    _STATUS_CODES: ClassVar[dict[int, str]] = {
        401: "unauthorized",
        403: "forbidden",
        404: "not_found",
        405: "method_not_allowed",
        413: "payload_too_large",
        400: "invalid_request",
        422: "invalid_request",
        500: "internal",
    }

    def __init__(self, app: ASGIApp, daemon: Daemon) -> None:
        self.app = app
        self.daemon = daemon

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        info: dict[str, Any] = {}
        scope["wosplan"] = info
        root = scope.get("root_path", "")
        tracker = ResponseTracker(send)
        try:
            await self.app(scope, receive, tracker)
        finally:
            status = tracker.status or 500
            path = scope.get("path", "")
            if path.removeprefix(root) != "/healthz":
                kind, logged = self._kind(scope, root)
                robot = (scope.get("path_params") or {}).get("robot_id")
                outcome = info.get("outcome") or (
                    "ok" if status < 400 else self._STATUS_CODES.get(status, f"http_{status}")
                )
                result = info.get("result")
                self.daemon.record(robot, kind, "http", outcome, t0, result, status, path if logged else None)

    @staticmethod
    def _kind(scope: Scope, root: str) -> tuple[str, bool]:
        """The counter's type of a request, and whether the log should name its path: the route's
        name, ``static:<mount>`` for a file under a mount, else ``no_route``. Never the client's
        path: each new one would be a new counter, kept for the daemon's life."""
        route = scope.get("route")
        mount = route.path if isinstance(route, Mount) else scope.get("root_path", "")[len(root) :]
        if mount:
            return f"static:{mount}", True
        name = getattr(route, "name", None)
        return (name, False) if name else ("no_route", True)


class _BodyRequest(Request):
    """A request whose JSON body, valid but past a limit of the parser, is refused as such.

    FastAPI answers any error of ``json()`` but a ``JSONDecodeError`` with a bare 400, which the
    handlers can only call unreadable text; an error raised here is its cause, answered instead
    (400, as malformed JSON is).
    """

    async def json(self) -> Any:
        try:
            return await super().json()
        except RecursionError:
            message = (
                "the body nests arrays or objects too deeply to be parsed (the JSON parser takes fewer "
                f"than {sys.getrecursionlimit()} levels)"
            )
        except ValueError as exc:
            if isinstance(exc, json.JSONDecodeError) or "integer string conversion" not in str(exc):
                raise
            message = f"a number in the body has more than {sys.get_int_max_str_digits()} digits"
        raise _HTTPError(
            "invalid_request", 400, f"{message}; send the request as docs/api.md describes", field="body"
        )


class _BodyRoute(APIRoute):
    """A route whose handler reads its body as :class:`_BodyRequest`."""

    def get_route_handler(self) -> Callable[[Request], Any]:
        handler = super().get_route_handler()

        async def read_body_within_limits(request: Request) -> Response:
            return await handler(_BodyRequest(request.scope, request.receive))

        return read_body_within_limits


def _mark(request: Request, outcome: str, result: dict[str, Any] | None = None) -> None:
    info = request.scope.get("wosplan")
    if info is not None:
        info["outcome"] = outcome
        if result is not None:
            info["result"] = result


_ERRORS: dict[int | str, dict[str, Any]] = {s: {"model": ErrorBody} for s in (400, 401, 404, 409, 413, 422)}


def create_app(
    cell_service: CellService,
    *,
    token: str | None = None,
    max_body_bytes: int = 1_000_000,
    owns_cell: bool = False,
    start_paused: bool = False,
    max_rate_hz: float = 500.0,
    max_ws_connections: int = MAX_WS_CONNECTIONS,
    allow_origins: Iterable[str] = (),
    max_state_frames: float = MAX_STATE_FRAMES,
) -> FastAPI:
    """Build the daemon's ASGI app around ``cell_service``.

    Args:
        cell_service: the cell to serve. token: bearer token (None: no auth; bind to loopback only).
        max_body_bytes: cap on HTTP bodies and WebSocket frames [bytes]. owns_cell: the lifespan
            starts the cell at start-up (``start_paused`` for a lockstep cell) and stops it at
            shutdown. max_rate_hz: largest ``state`` subscription rate [Hz]. max_ws_connections:
            WebSockets open at once; a handshake beyond them is refused (``too_many_connections``).
            max_state_frames: state frames per second all WebSocket ``state`` subscriptions together
            may ask for; a subscribe beyond it is refused (``invalid_request``).
        allow_origins: web origins (``http://host:port``) whose pages may send requests besides the
            daemon's own (:mod:`wosplan.server.origin`).
    """
    daemon = Daemon(
        cell_service,
        token=token,
        max_body_bytes=max_body_bytes,
        max_rate_hz=max_rate_hz,
        max_ws_connections=max_ws_connections,
        max_state_frames=max_state_frames,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        daemon.loop = asyncio.get_running_loop()
        cell_service.on_motion = daemon.on_motion_threadsafe
        if owns_cell:
            daemon.paused = bool(start_paused and cell_service.is_lockstep)
            cell_service.start(paused=daemon.paused)
        daemon.gc_pauses.install()
        log.info(
            "serving robots %s on the %s clock",
            ", ".join(cell_service.robots),
            "lockstep" if cell_service.is_lockstep else "realtime",
        )
        try:
            yield
        finally:
            try:
                daemon.closing = True
                cell_service.on_motion = None
                await ws_module.close_all(daemon)
                if owns_cell:
                    cell_service.stop()  # joins the dispatcher/physics threads, closes pybullet
                daemon.close()
            finally:
                daemon.gc_pauses.uninstall()  # (process-wide: never left behind)
            log.info("stopped")

    app = FastAPI(
        title="wosplan",
        version="1",
        summary="One real-time motion interface for collaborative robot arms.",
        description="The wire contract v1 and its extensions, documented in docs/api.md. "
        "The WebSocket /v1/ws is described in docs/api.md. Units: m, rad, s.",
        lifespan=lifespan,
        docs_url=None,  # FastAPI's pages load from a CDN; install_docs serves them offline
        redoc_url=None,
    )
    install_docs(app)
    app.state.daemon = daemon
    daemon.origin_guard = OriginGuard(token, allow_origins)
    install_handlers(app)
    # middleware: last added is outermost → CatchAll → AccessLog → Auth → BodyLimit → app
    app.add_middleware(BodyLimitMiddleware, max_bytes=max_body_bytes)
    if token is not None:
        app.add_middleware(AuthMiddleware, token=token)
    app.add_middleware(OriginMiddleware, guard=daemon.origin_guard)
    app.add_middleware(AccessLogMiddleware, daemon=daemon)
    app.add_middleware(CatchAllMiddleware)

    @app.get(
        "/healthz", tags=["daemon"], responses={200: {"content": {JSON_TYPE: {"example": {"status": "ok"}}}}}
    )
    async def healthz() -> Response:
        """Liveness (never needs a token)."""
        return json_response({"status": "ok"})

    @app.get(
        "/metrics",
        tags=["daemon"],
        response_class=Response,
        responses={200: {"content": {CONTENT_TYPE: {}}}, 401: {"model": ErrorBody}},
    )
    async def metrics() -> Response:
        """Prometheus text format: IK/plan time, tick lateness, missed ticks, requests and errors."""
        robots = [(rid, svc.metrics()) for rid, svc in cell_service.robots.items()]
        text = render(robots, daemon.counters, daemon.gc_pauses.snapshot(), dropped_records(),
                      cell_service.group_metrics(), timed_out_connections())
        return Response(text, media_type=CONTENT_TYPE)

    v1 = APIRouter(prefix="/v1", responses=_ERRORS, route_class=_BodyRoute)

    @v1.get("/robots", name="robots", tags=["robots"], responses={200: {"model": RobotsAnswer}})
    async def robots() -> Response:
        """The robots this daemon serves."""
        return json_response({"robots": [svc.info() for svc in cell_service.robots.values()]})

    @v1.get(
        "/robots/{robot_id}/state", name="get-state", tags=["robots"], responses={200: {"model": RobotState}}
    )
    async def state(robot_id: str) -> Response:
        """Measured and reference joint state, end-effector pose (6-list), motion and fault."""
        svc = cell_service.robot(robot_id)
        return Response(daemon.state_json(svc, 0.0), media_type=JSON_TYPE)

    async def run_op(request: Request, robot_id: str, kind: str, body: Any = None) -> Response:
        svc = cell_service.robot(robot_id)
        result = await daemon.submit(svc, kind, body)
        _mark(request, "ok", result)
        return json_response(result)

    @v1.post(
        "/robots/{robot_id}/rt-move-cartesian",
        name="rt-move-cartesian",
        tags=["motion"],
        responses={200: {"model": MoveAnswer}},
    )
    async def move_cartesian(robot_id: str, body: MoveCartesianBody, request: Request) -> Response:
        """Move the end effector through poses; preempts the active motion C2-continuously."""
        return await run_op(request, robot_id, "rt-move-cartesian", body)

    @v1.post(
        "/robots/{robot_id}/rt-move-joint",
        name="rt-move-joint",
        tags=["motion"],
        responses={200: {"model": MoveAnswer}},
    )
    async def move_joint(robot_id: str, body: MoveJointBody, request: Request) -> Response:
        """Move through joint waypoints [rad]; preempts the active motion C2-continuously."""
        return await run_op(request, robot_id, "rt-move-joint", body)

    @v1.post("/robots/{robot_id}/stop", name="stop", tags=["motion"], responses={200: {"model": MoveAnswer}})
    async def stop(robot_id: str, request: Request, body: EmptyBody | None = None) -> Response:
        """Bring the robot smoothly to rest within its limits (the active motion becomes cancelled).
        No body, or ``{}``: a key is refused, as on the WebSocket and MQTT."""
        return await run_op(request, robot_id, "stop")

    @v1.post("/robots/{robot_id}/gripper", name="gripper", tags=["motion"])
    async def gripper(robot_id: str, body: GripperBody, request: Request) -> Response:
        """Open or close the gripper; answers once the fingers stop (409 ``no_gripper`` without one)."""
        return await run_op(request, robot_id, "gripper", body)

    @v1.post("/robots/{robot_id}/reset", name="reset", tags=["robots"])
    async def reset(robot_id: str, request: Request) -> Response:
        """Extension: clear a fault; the robot holds its measured position at rest."""
        return await run_op(request, robot_id, "reset")

    @v1.get(
        "/robots/{robot_id}/motions/{motion_id}",
        name="motion",
        tags=["motion"],
        responses={200: {"model": MotionInfo}},
    )
    async def motion(robot_id: str, motion_id: str) -> Response:
        """A motion's status and timing (404 ``unknown_motion`` for ids never issued or forgotten)."""
        svc = cell_service.robot(robot_id)
        rec = svc.motion(motion_id)
        if rec is None:
            raise UnknownMotionError(
                f"robot {robot_id} has no motion {motion_id!r}; ids are the motion_id of a move answer "
                f"(the last {svc.limits.motions_kept} finished motions are kept)",
                motion_id=motion_id,
            )
        return json_response(motion_answer(rec))

    @v1.get(
        "/robots/{robot_id}/trace", name="trace", tags=["robots"], responses={200: {"model": TraceAnswer}}
    )
    async def trace(
        robot_id: str,
        last: float = Query(10.0, gt=0, allow_inf_nan=False, description="seconds of history, > 0"),
    ) -> Response:
        """What the dispatcher sent and read, one row per tick, for the last ``last`` seconds."""
        svc = cell_service.robot(robot_id)
        loop = asyncio.get_running_loop()
        data = await loop.run_in_executor(daemon.query_executor, lambda: dumps(svc.trace(last)))
        return Response(data, media_type=JSON_TYPE)

    @v1.get("/clock", name="clock", tags=["daemon"])
    async def clock() -> Response:
        """Extension: the robot clock now, ``{"time": t}`` [s since the daemon started]. Clients of the
        timestamped waypoint form map their own clock to it (offset = t - midpoint of the request)."""
        return json_response(
            {"time": cell_service.now(), "clock": "lockstep" if cell_service.is_lockstep else "realtime"}
        )

    # -- lockstep clock (extension) ---------------------------------------------------------------
    @v1.get("/sim", name="sim", tags=["sim"], responses={200: {"model": SimAnswer}})
    async def sim() -> Response:
        """Clock mode, robot-clock time [s], and whether the lockstep clock is paused."""
        return json_response(daemon.sim_info())

    async def sim_call(fn: Callable[[], Any]) -> None:
        await asyncio.get_running_loop().run_in_executor(daemon.sim_executor, fn)

    @v1.post("/sim/advance", name="sim-advance", tags=["sim"])
    async def sim_advance(body: AdvanceBody) -> Response:
        """Lockstep: run the simulated clock exactly ``seconds`` more, then stay paused; ``{"time"}``."""
        runner = daemon.runner()
        daemon.paused = True
        await sim_call(functools.partial(runner.advance, body.seconds))
        return json_response({"time": float(cell_service.now())})

    @v1.post("/sim/pause", name="sim-pause", tags=["sim"], responses={200: {"model": SimAnswer}})
    async def sim_pause() -> Response:
        """Lockstep: park the simulated clock at the next step."""
        runner = daemon.runner()
        daemon.paused = True
        await sim_call(runner.pause)
        return json_response(daemon.sim_info())

    @v1.post("/sim/resume", name="sim-resume", tags=["sim"], responses={200: {"model": SimAnswer}})
    async def sim_resume() -> Response:
        """Lockstep: free-run the simulated clock (as fast as the CPU allows)."""
        runner = daemon.runner()
        await sim_call(runner.resume)
        daemon.paused = False
        return json_response(daemon.sim_info())

    app.include_router(v1)
    ws_module.install(app, daemon)
    install_dashboard(app, cell_service)  # GET / and /ui/: the live dashboard (wosplan.server.ui)
    _document_auth(app, token is not None)
    return app


def _document_auth(app: FastAPI, required: bool) -> None:
    """Add the bearer scheme to the OpenAPI document of the /v1 routes and /metrics."""
    original = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = original()
        comps = schema.setdefault("components", {})
        comps.setdefault("securitySchemes", {})["bearer"] = {
            "type": "http",
            "scheme": "bearer",
            "description": "Required on /v1 routes and /metrics when the daemon has a token "
            f"(this one {'has' if required else 'has not'}).",
        }
        for path, ops in schema.get("paths", {}).items():
            if path.startswith("/v1") or path == "/metrics":
                for op in ops.values():
                    op["security"] = [{"bearer": []}] if required else [{}, {"bearer": []}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
