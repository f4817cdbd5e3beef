"""Where a streamed request's reply time goes: wall time of each step, on the real code path.

A realtime daemon (``wosplan serve``, the default cell) runs as a child process with wall-clock
timers wrapped around the steps of a WebSocket ``rt-move-cartesian``: on the event loop the frame's
parse and checks, the payload's validation and the hand-over to the robot's planning thread; on
that thread the pose parse, the IK, the stream timing, the reservation, the plan and the offer;
then the hand-back to the loop and the reply frame's send, and the waits between those steps. An
FR3 stream of :mod:`wosplan.bench.teleop` (the figure-eight, 5 poses 0.04 s apart, ``tail``) runs
against it, and the bare FastAPI/uvicorn WebSocket echo (:mod:`wosplan.bench.echo`) of the same
frame at the same rate is measured in the same run. Per step: the samples in the stream's window
(its two moves to the start included), p50, p90 and p99 [ms], beside the client's reply time and the
echo's. The timers cost a few microseconds each, so the steps add up to a little more than without
them.

Usage: ``python -m wosplan.bench.request_path [--rate 25] [--form durations|times] [--seconds 5]
[--json]`` (also ``python benchmarks/bench_request_path.py``).
"""

from __future__ import annotations

import argparse
import atexit
import inspect
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["GAPS", "STEPS", "format_text", "gaps", "main", "run"]

#: The timed steps: (label, where, module, attribute path). "loop": the event loop; "robot": the
#: robot's planning thread.
STEPS: tuple[tuple[str, str, str, str], ...] = (
    ("frame: parse, checks, hand-over (total)", "loop", "wosplan.server.ws", "Connection._handle"),
    ("  JSON parse of the frame", "loop", "wosplan.server.ws", "load_object"),
    ("  payload validation (pydantic)", "loop", "wosplan.server.ws", "parse"),
    ("  hand-over to the planning thread", "loop", "wosplan.server.daemon", "Daemon.submit"),
    ("move_cartesian (total)", "robot", "wosplan.service.robot", "RobotService.move_cartesian"),
    ("  pose parse", "robot", "wosplan.kinematics.poses", "PoseCache.parse"),
    ("  IK", "robot", "wosplan.kinematics.ik", "IKSolver.solve_path"),
    ("  stream timing", "robot", "wosplan.service.stream", "StreamClock.durations"),
    ("  stream timing (timestamps)", "robot", "wosplan.service.stream", "StreamClock.times"),
    ("  switch tick reservation", "robot", "wosplan.dispatch.box", "TrajectoryBox.reserve"),
    ("  plan", "robot", "wosplan.service.robot", "RobotService._plan_timed_tail"),
    ("  offer", "robot", "wosplan.dispatch.box", "TrajectoryBox.offer"),
    ("answer to wire dict", "robot", "wosplan.server.daemon", "move_answer"),
    ("hand-back call (call_soon_threadsafe)", "robot", "wosplan.server.daemon", "_hand_back"),
    ("future settled on the loop", "loop", "wosplan.server.daemon", "_settle"),
    ("frame send (starlette, uvicorn, websockets)", "loop", "starlette.websockets", "WebSocket.send"),
)

#: The waits between steps: (label, where, (from step, "end" or "start"), (to step, "start" or
#: "end")), each from a mark of one step to the first mark of the other at or after it. The
#: stream's client subscribes to no state or motion events, so every frame sent is a reply.
_SEND = "frame send (starlette, uvicorn, websockets)"
GAPS: tuple[tuple[str, str, tuple[str, str], tuple[str, str]], ...] = (
    ("wait for the planning thread to start", "robot",
     ("  hand-over to the planning thread", "end"), ("move_cartesian (total)", "start")),
    ("wait for the loop to run the hand-back", "loop",
     ("hand-back call (call_soon_threadsafe)", "start"), ("future settled on the loop", "start")),
    ("settled to the reply's send", "loop", ("future settled on the loop", "start"), (_SEND, "start")),
    ("in the daemon: frame parse to reply sent", "",
     ("frame: parse, checks, hand-over (total)", "start"), (_SEND, "end")),
)  # fmt: skip


def _target(module: str, path: str) -> tuple[Any, str, Callable[..., Any]]:
    """``(owner, name, function)`` of a step: the module or class holding it."""
    import importlib

    owner: Any = importlib.import_module(module)
    *outer, name = path.split(".")
    for part in outer:
        owner = getattr(owner, part)
    return owner, name, getattr(owner, name)


def _install_timers(acc: dict[str, list[tuple[float, float]]]) -> None:
    for label, _, module, path in STEPS:
        owner, name, fn = _target(module, path)

        def timed(*a: Any, _fn: Callable[..., Any] = fn, _label: str = label, **k: Any) -> Any:
            t = time.perf_counter()
            try:
                return _fn(*a, **k)
            finally:
                end = time.perf_counter()
                acc[_label].append((end, end - t))  # (when, how long): the stream's window is cut out

        async def timed_async(*a: Any, _fn: Callable[..., Any] = fn, _label: str = label, **k: Any) -> Any:
            t = time.perf_counter()
            try:
                return await _fn(*a, **k)
            finally:
                end = time.perf_counter()
                acc[_label].append((end, end - t))

        setattr(owner, name, timed_async if inspect.iscoroutinefunction(fn) else timed)


def gaps(acc: dict[str, list[tuple[float, float]]], t0: float, t1: float) -> dict[str, np.ndarray]:
    """Each of :data:`GAPS` [s], for its ``from`` marks within ``[t0, t1]`` that have a ``to`` mark
    before the next ``from`` mark."""
    out = {}
    def marks(step: str, side: str) -> np.ndarray:
        return np.sort([end - (0.0 if side == "end" else dt) for end, dt in acc.get(step, [])])

    for label, _, src, dst in GAPS:
        a, b = marks(*src), marks(*dst)
        a = a[(a >= t0) & (a <= t1)]
        if a.size == 0 or b.size == 0:
            continue
        i = np.searchsorted(b, a)
        keep = i < b.size
        a, matched = a[keep], b[i[keep]]
        # a mark whose match comes after the next mark has none of its own (a request that took
        # another way: the HTTP moves to the stream's start settle, but send no WebSocket frame)
        own = np.append(matched[:-1] < a[1:], True)
        out[label] = matched[own] - a[own]
    return out


def _serve_traced(out: str, argv: list[str]) -> int:
    """The child: ``wosplan serve argv`` with the timers; their samples go to ``out`` at exit."""
    acc: dict[str, list[tuple[float, float]]] = defaultdict(list)
    _install_timers(acc)

    def dump() -> None:
        with open(out, "w") as f:
            json.dump(acc, f)

    atexit.register(dump)
    from wosplan.cli.main import main as cli_main

    sys.argv = ["wosplan", "serve", *argv]
    return int(cli_main() or 0)


def run(rate: float = 25.0, form: str = "durations", seconds: float = 5.0) -> dict[str, Any]:
    """The echo floor, then one traced FR3 stream; ``{"steps", "reply", "echo", ...}`` [ms]."""
    from wosplan.bench import echo
    from wosplan.bench._common import spawn_daemon, summarize
    from wosplan.bench.teleop import realtime_stream
    from wosplan.config import load_cell
    from wosplan.errors import ValidationError
    from wosplan.kinematics.model import RobotModel

    if form not in ("durations", "times"):
        raise ValidationError(f"form must be durations or times, got {form!r}", field="form")
    model = RobotModel(load_cell().robot("fr3"))
    floor = echo.run(max(2.0, seconds / 2), rate)["ws"]
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "steps.json")
        with spawn_daemon(serve=("-m", "wosplan.bench.request_path", "--serve-traced", out, "--")) as d:
            realtime_stream(d, 25.0, "durations", 0.6, model)  # warm-up, as wosplan bench teleop
            t0 = time.perf_counter()  # (CLOCK_MONOTONIC: the child's readings are on the same clock)
            figs = realtime_stream(d, rate, form, seconds, model, 1)
            t1 = time.perf_counter()
        with open(out) as f:
            acc = json.load(f)
    steps = {}
    rows = [(label, where, np.asarray([dt for end, dt in acc.get(label, []) if t0 <= end <= t1]))
            for label, where, _, _ in STEPS]  # the stream's requests only: not the warm-up's moves
    waits = gaps(acc, t0, t1)
    rows += [(label, where, waits[label]) for label, where, _, _ in GAPS if label in waits]
    for label, where, v in rows:
        if v.size:
            steps[label] = {"where": where, **summarize(v * 1e3)}
    return {"rate_hz": rate, "form": form, "seconds": seconds, "steps": steps, "reply": figs["reply"],
            "echo": floor, "plan_p50_ms": figs["plan_p50_ms"]}  # fmt: skip


def format_text(r: dict[str, Any]) -> str:
    """The table of :func:`run`'s result."""
    echo_p50 = r["echo"]["p50_ms"]
    lines = [
        f"FR3 stream, {r['rate_hz']:g} Hz, {r['form']} form, {r['seconds']:g} s: wall time per step [ms]",
        f"  {'step':<44} {'where':<6} {'n':>5} {'p50':>7} {'p90':>7} {'p99':>7}",
    ]
    def row(label: str, where: str, s: dict[str, Any]) -> str:
        figs = " ".join(f"{s[k]:7.3f}" for k in ("p50_ms", "p90_ms", "p99_ms"))
        return f"  {label:<44} {where:<6} {s['n']:5d} {figs}"

    lines += [row(label, s["where"], s) for label, s in r["steps"].items()]
    rep = r["reply"]
    lines.append(row("reply at the client", "", rep))
    lines.append(
        row("bare FastAPI/uvicorn echo, same frame and rate", "", r["echo"])
        + f"   (reply p50 = {rep['p50_ms'] / echo_p50:.2f}x the echo's)"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--serve-traced"]:
        rest = argv[2:]
        return _serve_traced(argv[1], rest[1:] if rest[:1] == ["--"] else rest)
    ap = argparse.ArgumentParser(
        prog="python -m wosplan.bench.request_path", description=(__doc__ or "").splitlines()[0]
    )
    ap.add_argument("--rate", type=float, default=25.0)
    ap.add_argument("--form", choices=("durations", "times"), default="durations")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    r = run(args.rate, args.form, args.seconds)
    print(json.dumps(r, indent=2) if args.json else format_text(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
