"""The ``wosplan`` command: ``serve``, ``robots`` and ``bench``."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import Any

from wosplan._requires import MissingDependencyError, require

__all__ = ["build_parser", "main"]


def _add_serve(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "serve",
        help="run the motion daemon (HTTP + WebSocket)",
        description="Run the wosplan daemon: the wire contract v1 over HTTP and the WebSocket /v1/ws "
        "(docs/api.md). Flags override WOSPLAN_* environment variables. Without a token the daemon "
        "listens on loopback only.",
    )
    p.add_argument(
        "--cell", metavar="FILE", help="cell TOML file (default: the embedded fr3 + lite6 + ur5 cell)"
    )
    p.add_argument("--host", metavar="H", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", metavar="P", type=int, help="TCP port (default 8080)")
    p.add_argument(
        "--token", metavar="T", help="bearer token required on /v1 and /metrics (env WOSPLAN_TOKEN)"
    )
    p.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        help="realtime (default) or lockstep: a simulated clock that starts paused and is "
        "paced with POST /v1/sim/advance",
    )
    p.add_argument("--gui", action="store_true", default=None, help="open the pybullet GUI")
    p.add_argument("--log-level", metavar="L", help="debug, info (default), warning, error or critical")
    p.add_argument(
        "--max-body-bytes", metavar="N", type=int, help="HTTP body / WebSocket frame cap (default 1000000)"
    )
    p.add_argument("--max-waypoints", metavar="N", type=int, help="waypoints per request (default 10000)")
    p.add_argument(
        "--max-ws-connections", metavar="N", type=int, help="WebSockets open at once (default 256)"
    )
    p.add_argument(
        "--max-state-frames",
        metavar="F",
        type=float,
        help="state frames a second all WebSocket state subscriptions may ask for (default 5000)",
    )
    p.add_argument(
        "--allow-origin",
        metavar="ORIGIN",
        action="append",
        help="a web origin (http://host:port) whose browser pages may send requests, besides the "
        "daemon's own dashboard; repeatable (default: none)",
    )
    p.add_argument(
        "--request-timeout",
        metavar="S",
        type=float,
        help="seconds a connection has to send a whole HTTP request, from its start and after each "
        "answer; one that has not is closed (default 10)",
    )
    p.add_argument(
        "--rt-priority",
        metavar="N",
        type=int,
        help="opt-in SCHED_FIFO priority 1..99 of the dispatcher threads; the physics runs at N-1, "
        "the event loop at N-2 and the planning threads at N-3, where those are 1 or more (Linux, "
        "needs CAP_SYS_NICE)",
    )
    p.add_argument(
        "--cpu-latency",
        metavar="US",
        type=int,
        help="opt-in: hold a Linux PM QoS CPU wake-up latency of US microseconds while serving (0: "
        "idle CPUs poll, so a request after an idle gap does not wait for a halted CPU; needs "
        "write access to /dev/cpu_dma_latency)",
    )
    p.add_argument(
        "--physics",
        choices=("process", "thread"),
        help="where the realtime physics runs: process (default on POSIX: pybullet in a child "
        "process, off the daemon's GIL) or thread (in the daemon; always so in lockstep or with --gui)",
    )
    p.add_argument(
        "--ws-compression",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="take permessage-deflate on the WebSocket (default off, env WOSPLAN_WS_COMPRESSION: on "
        "loopback or a LAN it adds latency to every frame)",
    )
    p.add_argument(
        "--qp-solver",
        choices=("osqp", "active-set"),
        help="what solves a joint whose plan would break a limit: osqp (default, env "
        "WOSPLAN_QP_SOLVER) or active-set (exact too, a little faster on binding requests)",
    )
    p.add_argument(
        "--stream-timing",
        choices=("grid", "paper"),
        help="grid (default, env WOSPLAN_STREAM_TIMING): waypoint times on control ticks, a stream's "
        "continuation keeps its schedule; paper: durations count from each request's switch tick",
    )
    _add_mqtt_flags(p)
    p.set_defaults(func=_serve)


#: ``serve`` flags of the MQTT bridge, each the setting of the same name (env ``WOSPLAN_<NAME>``).
_MQTT_FLAGS = (
    ("mqtt", "URL", "connect to an MQTT broker, mqtt://HOST[:PORT] or mqtts:// (env WOSPLAN_MQTT)"),
    ("mqtt_name", "NAME", "this daemon's topic level (default: the host name)"),
    ("mqtt_username", "USER", "broker username"),
    ("mqtt_password", "PASS", "broker password (prefer env WOSPLAN_MQTT_PASSWORD: flags show in ps)"),
    ("mqtt_ca_file", "FILE", "CA certificate(s) to verify the broker (TLS; default: the system's)"),
    ("mqtt_cert_file", "FILE", "client certificate (TLS)"),
    ("mqtt_key_file", "FILE", "client certificate's key (TLS)"),
    ("mqtt_prefix", "P", "first topic level(s) (default wos)"),
    ("mqtt_state_hz", "HZ", "rate of each robot's state topic (default 10)"),
)


def _add_mqtt_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("MQTT bridge", "the /v1/ws envelope over a broker (docs/api.md, MQTT)")
    for name, metavar, help_text in _MQTT_FLAGS:
        kind = float if name == "mqtt_state_hz" else str
        g.add_argument("--" + name.replace("_", "-"), dest=name, metavar=metavar, type=kind, help=help_text)
    g.add_argument("--mqtt-tls", action="store_true", default=None, help="connect with TLS (as mqtts://)")


def _settings_errors(exc: Any, flags: dict[str, Any]) -> list[str]:
    """One line per refused setting, naming where it came from: the flag, or the ``WOSPLAN_*``
    variable (what is not a flag came from the environment), its value and what it must be."""
    from wosplan.server.config import env_var, serve_flag

    lines = []
    for err in exc.errors(include_url=False):
        field = str(err["loc"][0]) if err["loc"] else ""
        source = serve_flag(field) if field in flags else env_var(field)
        lines.append(f"invalid {source} {err.get('input')!r}: {err['msg']}")
    return lines


def _serve(args: argparse.Namespace) -> int:
    require("pybullet", "wosplan serve")  # first: the server's modules import it
    from pydantic import ValidationError as SettingsError

    from wosplan.errors import WosplanError
    from wosplan.server.config import ServerSettings
    from wosplan.server.run import ServeRefusedError, serve

    overrides = {
        k: v
        for k, v in {
            "host": args.host,
            "port": args.port,
            "token": args.token,
            "cell": args.cell,
            "clock": args.clock,
            "gui": args.gui,
            "log_level": args.log_level,
            "max_body_bytes": args.max_body_bytes,
            "max_waypoints": args.max_waypoints,
            "max_ws_connections": args.max_ws_connections,
            "max_state_frames": args.max_state_frames,
            "request_timeout": args.request_timeout,
            "allow_origins": args.allow_origin,
            "rt_priority": args.rt_priority,
            "cpu_latency": args.cpu_latency,
            "physics": args.physics,
            "ws_compression": args.ws_compression,
            "qp_solver": args.qp_solver,
            "stream_timing": args.stream_timing,
        }.items()
        if v is not None
    }
    for name in (*(f[0] for f in _MQTT_FLAGS), "mqtt_tls"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    try:
        settings = ServerSettings(**overrides)
    except SettingsError as exc:
        for line in _settings_errors(exc, overrides):
            print(f"wosplan serve: {line}", file=sys.stderr)
        return 2
    try:
        serve(settings, settings.cell)
    except ServeRefusedError as exc:
        print(f"wosplan serve: {exc}", file=sys.stderr)
        return 2
    except WosplanError as exc:  # a cell that cannot start (bad config, a missing extra, an arm offline)
        print(f"wosplan serve: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    return 0


def _add_robots(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("robots", help="list the robots of a cell", description="Print the cell's robots.")
    p.add_argument("--cell", metavar="FILE", help="cell TOML file (default: the embedded cell)")
    p.set_defaults(func=_robots)


def _robots(args: argparse.Namespace) -> int:
    from wosplan.config import load_cell
    from wosplan.errors import WosplanError

    try:
        cell = load_cell(args.cell or os.environ.get("WOSPLAN_CELL") or None)
    except WosplanError as exc:
        print(f"wosplan robots: {exc}", file=sys.stderr)
        return 2
    rows = [("id", "model", "dof", "hz", "driver", "ee_frame")]
    rows += [(r.id, r.model, str(r.dof), f"{r.control_hz:g}", r.driver.kind, r.ee_frame) for r in cell.robots]
    print(_table(rows, right=(2, 3)))
    return 0


def _table(rows: Sequence[Sequence[str]], right: Sequence[int] = ()) -> str:
    """``rows`` as aligned columns, each as wide as its widest cell (numbers in ``right`` flush right)."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]

    def line(row: Sequence[str]) -> str:
        pairs = enumerate(zip(row, widths, strict=True))
        cells = (c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in pairs)
        return "  ".join(cells).rstrip()

    return "\n".join(line(row) for row in rows)


def _add_bench(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="benchmarks (listed by --help)", description="Run a benchmark.")
    bench_sub = p.add_subparsers(dest="bench", metavar="BENCH")
    try:
        module = importlib.import_module("wosplan.bench.cli")
    except ImportError as exc:
        if exc.name not in ("wosplan.bench.cli", "wosplan.bench"):
            raise
        p.set_defaults(func=_no_bench)
        return
    module.add_parsers(bench_sub)
    p.set_defaults(func=lambda _args: (p.print_help(), 2)[1])


def _no_bench(_args: argparse.Namespace) -> int:
    print(
        "wosplan bench: the benchmarks are not installed in this build (wosplan.bench.cli is missing)",
        file=sys.stderr,
    )
    return 2


def build_parser() -> argparse.ArgumentParser:
    """The ``wosplan`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="wosplan",
        description="wosplan: one real-time motion interface for collaborative robot arms.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_serve(sub)
    _add_robots(sub)
    _add_bench(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (2 for usage errors and refusals)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except MissingDependencyError as exc:
        print(exc, file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
