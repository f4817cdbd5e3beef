"""``wosplan bench echo``: the socket path's floor, a bare FastAPI/uvicorn echo.

The daemon's reply latency mixes what wosplan does (validation, IK, planning, the executor hop)
with what Python's HTTP and WebSocket stacks cost on this machine. This bench serves an app with
nothing in it - ``POST /echo`` and the WebSocket ``/ws`` answer the parsed JSON body straight back -
with uvicorn in a child process (``python -m wosplan.bench.echo --port P``, uvicorn's settings as
the daemon's: no access log, no permessage-deflate), and times it from this process with the same
clients and pacing as ``wosplan bench e2e``'s teleop scenarios: a 5-waypoint ``rt-move-cartesian``
frame at 25 Hz over one ``websockets.sync`` connection, then over one ``httpx.Client`` keep-alive
connection. ``wosplan bench report`` prints the daemon's figures as ratios to these.
"""

# no ``from __future__ import annotations``: FastAPI reads the WebSocket parameter's annotation

import argparse
import json
import sys
import time
from typing import Any

from wosplan.bench._common import format_summary, free_port, paced, serve_child, summarize, summary_header
from wosplan.errors import WosplanError

__all__ = ["RATE_HZ", "add_parser", "create_app", "frame", "run"]

#: Request rate [Hz] of both clients (e2e's teleop rate: the idle gap between requests matters).
RATE_HZ = 25.0


def frame(k: int) -> dict[str, Any]:
    """Request ``k``: the shape and size of e2e's teleop frame (5 poses, 0.04 s apart)."""
    wps = [{"pose": [0.45, 0.1 + 1e-3 * (k + i), 0.4, 3.14159, 0.0, 0.0], "duration": 0.04} for i in range(5)]
    return {
        "id": k,
        "robot_id": "fr3",
        "type": "rt-move-cartesian",
        "payload": {"waypoints": wps, "on_infeasible": "tail"},
    }


def create_app() -> Any:
    """The bare app: ``GET /healthz``, ``POST /echo`` and the WebSocket ``/ws``."""
    import orjson
    from fastapi import FastAPI, Request, Response, WebSocket, WebSocketDisconnect

    app = FastAPI()

    @app.get("/healthz")
    async def healthz() -> dict[str, bool]:
        return {"ok": True}

    @app.post("/echo")
    async def echo(request: Request) -> Response:
        body = orjson.loads(await request.body())
        return Response(orjson.dumps(body), media_type="application/json")

    @app.websocket("/ws")
    async def ws(sock: WebSocket) -> None:
        await sock.accept()
        try:
            while True:
                req = orjson.loads(await sock.receive_text())
                reply = {"id": req.get("id"), "ok": True, "result": req.get("payload")}
                await sock.send_text(orjson.dumps(reply).decode())
        except WebSocketDisconnect:
            return

    return app


def run(seconds: float = 3.0, rate: float = RATE_HZ, rt_priority: int | None = None) -> dict[str, Any]:
    """Serve the echo app in a child process; time ``seconds`` of WebSocket, then HTTP requests at
    ``rate`` [Hz]. ``{"ws": summary, "http": summary, "rate_hz", "seconds"}`` (timings [ms]).
    rt_priority: the server's event loop at SCHED_FIFO, as a daemon's under ``--rt-priority``
    (the floor of a bench whose clients run under ``realtime_clients``)."""
    import httpx
    from websockets.sync.client import connect

    if not (seconds > 0 and rate > 0):
        raise WosplanError("seconds and rate must be positive")
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    out: dict[str, Any] = {"rate_hz": rate, "seconds": seconds}
    args = ["-m", "wosplan.bench.echo", "--port", str(port)]
    if rt_priority is not None:
        args += ["--rt-priority", str(rt_priority)]
    with serve_child(args, url, name="the echo server"):
        with connect(f"ws://127.0.0.1:{port}/ws", max_size=None) as ws:
            for k in range(10):  # warm-up
                ws.send(json.dumps(frame(k)))
                ws.recv(timeout=10)
            lat = []
            for k, _ in paced(rate, seconds):
                text = json.dumps(frame(k))
                t0 = time.perf_counter()
                ws.send(text)
                reply = json.loads(ws.recv(timeout=10))
                lat.append((time.perf_counter() - t0) * 1e3)
                if reply["id"] != k:
                    raise WosplanError(f"echo reply id {reply['id']} for request {k}")
            out["ws"] = summarize(lat)
        with httpx.Client(base_url=url, timeout=10) as http:
            headers = {"Content-Type": "application/json"}
            for k in range(10):
                http.post("/echo", content=json.dumps(frame(k)["payload"]), headers=headers)
            lat = []
            for k, _ in paced(rate, seconds):
                body = json.dumps(frame(k)["payload"])
                t0 = time.perf_counter()
                r = http.post("/echo", content=body, headers=headers)
                r.json()
                lat.append((time.perf_counter() - t0) * 1e3)
            out["http"] = summarize(lat)
    return out


def format_text(r: dict[str, Any]) -> str:
    """The two summaries as text."""
    return "\n".join(
        [
            f"bare FastAPI/uvicorn echo, a 5-waypoint frame at {r['rate_hz']:g} Hz, {r['seconds']:g} s each",
            summary_header(),
            format_summary("WebSocket round trip", r["ws"]),
            format_summary("HTTP keep-alive", r["http"]),
        ]
    )


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Register ``echo`` on a bench sub-parser set."""
    p = sub.add_parser(
        "echo",
        help="the socket path's floor: a bare FastAPI/uvicorn echo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=float, default=3.0, help="length of each client's run [s] (default 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of ``wosplan bench echo``; returns the exit code."""
    try:
        r = run(args.seconds)
    except WosplanError as exc:
        print(f"wosplan bench echo: {exc.message}", file=sys.stderr)
        return 2
    print(json.dumps(r, indent=2) if args.json else format_text(r))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m wosplan.bench.echo --port P``: serve the echo app on 127.0.0.1 until SIGINT."""
    import uvicorn

    p = argparse.ArgumentParser(prog="python -m wosplan.bench.echo", description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--rt-priority", type=int, help="SCHED_FIFO priority of the event loop")
    args = p.parse_args(argv)
    if args.rt_priority is not None:
        from wosplan.dispatch.priority import apply_realtime_priority

        apply_realtime_priority(args.rt_priority, "echo event loop", reset_on_fork=True)
    uvicorn.run(
        create_app(),
        host="127.0.0.1",
        port=args.port,
        log_level="warning",
        access_log=False,
        ws_per_message_deflate=False,
        ws_ping_interval=20.0,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
