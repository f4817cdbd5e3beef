"""``wosplan bench teleop``: FR3 teleoperation streams against the socket floor (issue 19).

The operator is the Cartesian figure-eight of :mod:`wosplan.bench.teleop_path` (about 0.27 m/s,
joints up to about 1 rad/s), streamed as the paper's buffer (the last 5 samples, 0.04 s apart,
``rt-move-cartesian``, ``tail``) at 25 and 50 Hz, in the duration form and the timestamped form
(each sample due :data:`TS_DELAY` after it was taken). Two daemons run one after the other, each a
child ``wosplan serve`` on the realtime clock: ``--stream-timing grid`` (the default) and
``--stream-timing paper`` (the paper's form: each request's durations count from its own switch
tick), so one run compares them. The floor is measured in the same run: a bare FastAPI/uvicorn
WebSocket echo (:mod:`wosplan.bench.echo`) of the same frame at the same rate in its own process.

Per stream: WS reply p50 / p99 [ms] (and as multiples of the echo's p50), the daemon's plan time per
request (``plan_ms``), requests stretched and refused, the lag (the delay d that best maps the
dispatched TCP path onto the operator's path shifted by d), the path error there (mean TCP
distance), the largest qdd step between consecutive ticks in the steady part [rad/s^2], and the
structure and IK cache hit rates from ``/metrics``.

``--figure PATH`` instead draws the reference's acceleration of both timings in lockstep
(deterministic: same stream, same send delays) into a PNG.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from wosplan.bench.teleop_path import RAMP_S, operator_pose, stream_payload
from wosplan.errors import WosplanError

__all__ = [
    "TARGETS",
    "add_parser",
    "figure",
    "lockstep_stream",
    "qdd_step",
    "realtime_stream",
    "run",
    "stream_figures",
]

#: Buffer: waypoints, spacing [s]; the timestamped form's delay [s]; rates [Hz].
N, SPACING, TS_DELAY, RATES = 5, 0.04, 0.2, (25.0, 50.0)
#: The issue's targets: reply p50 / p99 as multiples of the echo's p50; plan p50 / p99 [ms]; the
#: share of stretched requests; the lag's slack over the buffer (control periods); path error [m].
TARGETS = {
    "reply_p50_x_echo": 2.0,
    "reply_p99_x_echo": 5.0,
    "plan_p50_ms": 0.3,
    "plan_p99_ms": 1.0,
    "stretched_share": 0.02,
    "lag_slack_periods": 2,
    "path_error_m": 3e-3,
}
#: The steady part starts this long after the stream's start [s] (the ease-in and cold caches).
STEADY_FROM = RAMP_S + 0.5


# -- figures of one stream -------------------------------------------------------------------------
def qdd_step(t: np.ndarray, qdd: np.ndarray, t_from: float, t_to: float) -> float:
    """The largest |qdd[k+1] - qdd[k]| over joints between consecutive ticks in [t_from, t_to]
    [rad/s^2]."""
    m = (t >= t_from) & (t <= t_to)
    if m.sum() < 2:
        return math.nan
    return float(np.abs(np.diff(qdd[m], axis=0)).max())


def best_lag(
    t: np.ndarray, P: np.ndarray, home: list[float], t0: float, window: tuple[float, float]
) -> tuple[float, float]:
    """The delay d [s] that best maps the TCP path ``P`` (at robot times ``t``) onto the operator's
    path shifted by d, and the mean distance there [m], over ``window`` (robot times); both NaN
    when no sample lies in the window (a stream shorter than its ease-in)."""
    m = (t >= window[0]) & (t <= window[1])
    if not m.any():
        return math.nan, math.nan
    best = (math.inf, math.nan)
    for d in np.arange(0.05, 0.45, 0.0025):
        ref = np.array([operator_pose(home, x - t0 - d)[:3] for x in t[m]])
        err = float(np.linalg.norm(P[m] - ref, axis=1).mean())
        best = min(best, (err, float(d)))
    return best[1], best[0]


def stream_figures(
    replies: list[dict[str, Any]],
    trace: dict[str, np.ndarray],
    fk: Callable[[np.ndarray], np.ndarray],
    home: list[float],
    t0: float,
    t_end: float,
) -> dict[str, Any]:
    """Refusals, applied policies, plan time, lag, path error and qdd step of one stream."""
    ok = [r["result"] for r in replies if r.get("ok")]
    errors: dict[str, int] = {}
    for r in replies:
        if not r.get("ok"):
            code = r.get("error", {}).get("code", "?")
            errors[code] = errors.get(code, 0) + 1
    applied: dict[str, int] = {}
    for r in ok:
        a = r["plan"]["applied"]
        applied[a] = applied.get(a, 0) + 1
    window = (t0 + STEADY_FROM, t_end)
    m = (trace["t"] >= window[0] - 0.5) & (trace["t"] <= window[1])
    t = trace["t"][m]
    P = np.array([fk(q) for q in trace["q_ref"][m]]) if m.any() else np.zeros((0, 3))
    lag, err = best_lag(t, P, home, t0, window)
    plan = np.array([r["timing"]["plan_ms"] for r in ok]) if ok else np.array([math.nan])
    # the planning thread's own CPU: the rest of plan_ms it waited for a CPU
    cpu = np.array([r["timing"].get("plan_cpu_ms", math.nan) for r in ok]) if ok else np.array([math.nan])
    return {
        "requests": len(replies),
        "refused": len(replies) - len(ok),
        "errors": errors,
        "applied": applied,
        "stretched": applied.get("stretch", 0),
        # waypoints the daemon planned without: already due, or dropped because the arm was behind
        "dropped": sum(N - len(r["plan"]["durations"]) for r in ok),
        "plan_p50_ms": float(np.percentile(plan, 50)),
        "plan_p99_ms": float(np.percentile(plan, 99)),
        "plan_cpu_p50_ms": float(np.percentile(cpu, 50)),
        "plan_cpu_p99_ms": float(np.percentile(cpu, 99)),
        "lag_ms": lag * 1e3,
        "path_error_mm": err * 1e3,
        "qdd_step": qdd_step(trace["t"], trace["qdd_ref"], *window),
    }


# -- lockstep (deterministic): the figure ----------------------------------------------------------
def lockstep_stream(
    stream_timing: str, *, form: str = "durations", rate: float = 25.0, seconds: float = 4.0, seed: int = 19
) -> dict[str, Any]:
    """One FR3 stream through an in-process lockstep daemon (real server, WebSocket) with
    ``stream_timing``; each request reaches the daemon 0 to 30 ms after its sample. Returns the
    replies, the trace (robot times), the stream's start ``t0`` and figures."""
    import logging

    import httpx
    from websockets.sync.client import connect

    from wosplan.config import load_cell
    from wosplan.kinematics.model import RobotModel
    from wosplan.server.app import create_app
    from wosplan.server.config import ServerSettings
    from wosplan.server.run import serve_in_thread
    from wosplan.service.cell import CellService
    from wosplan.service.robot import ServiceLimits

    logging.getLogger("wosplan.access").setLevel(logging.WARNING)
    cfg = load_cell()
    cell = CellService(cfg, clock_mode="lockstep", limits=ServiceLimits(stream_timing=stream_timing))
    model = RobotModel(cell.robot("fr3").config)
    rng = np.random.default_rng(seed)
    try:
        app = create_app(cell, owns_cell=True, start_paused=True)
        with (
            serve_in_thread(app, ServerSettings(log_level="warning"), thread_name="teleop-uvicorn") as srv,
            httpx.Client(base_url=srv.url, timeout=60) as http,
        ):

            def ok(method: str, path: str, body: Any = None) -> Any:
                r = http.request(method, path, json=body)
                if r.status_code != 200:
                    raise WosplanError(f"{method} {path}: {r.status_code} {r.text[:300]}")
                return r.json()

            ok("POST", "/v1/sim/advance", {"seconds": 1.0})
            home = ok("GET", "/v1/robots/fr3/state")["pose"]
            now = ok("GET", "/v1/sim")["time"]
            t0 = now + 0.05
            replies = []
            with connect(srv.ws_url, max_size=None) as ws:
                for k in range(round(seconds * rate)):
                    send_at = t0 + k / rate + rng.uniform(0.0, 0.03)
                    if send_at > now:  # else the previous request was later than this one's slot
                        now = ok("POST", "/v1/sim/advance", {"seconds": send_at - now})["time"]
                    delay = TS_DELAY if form == "times" else None
                    payload = stream_payload(home, k, rate, SPACING, delay=delay, t0=t0)
                    frame = {"id": k, "robot_id": "fr3", "type": "rt-move-cartesian", "payload": payload}
                    ws.send(json.dumps(frame))
                    replies.append(json.loads(ws.recv(timeout=60)))
            t_end = now
            ok("POST", "/v1/sim/advance", {"seconds": 1.0})
            data = ok("GET", "/v1/robots/fr3/trace?last=60")
    finally:
        cell.stop()
    trace = {k: np.asarray(v, dtype=float) for k, v in data.items()}
    figs = stream_figures(replies, trace, model.fk_position, home, t0, t_end)
    return {"replies": replies, "trace": trace, "t0": t0, "t_end": t_end, "figures": figs}


def figure(path: str, seconds: float = 4.0) -> dict[str, Any]:
    """Draw qdd_ref of both timings (lockstep, 25 Hz, duration form) into the PNG ``path``; returns
    both streams' figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {timing: lockstep_stream(timing, seconds=seconds) for timing in ("grid", "paper")}
    tr = runs["grid"]["trace"]
    t0 = runs["grid"]["t0"]
    m = (tr["t"] >= t0 + STEADY_FROM) & (tr["t"] <= runs["grid"]["t_end"])
    joint = int(np.argmax(np.abs(np.diff(tr["qdd_ref"][m], axis=0)).max(axis=0)))
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, sharey=True)
    for ax, timing, label in (
        (axes[0], "grid", "grid timing (continuations keep their schedule)"),
        (axes[1], "paper", "paper timing (durations from each switch tick)"),
    ):
        r = runs[timing]
        tr = r["trace"]
        m = (tr["t"] >= r["t0"] + STEADY_FROM) & (tr["t"] <= r["t_end"])
        f = r["figures"]
        ax.plot(tr["t"][m] - r["t0"], tr["qdd_ref"][m, joint], lw=1.0)
        ax.set_ylabel(f"qdd_ref joint {joint + 1} [rad/s²]")
        ax.set_title(
            f"{label}: stretched {f['stretched']}/{f['requests']}, lag {f['lag_ms']:.0f} ms, "
            f"largest qdd step {f['qdd_step']:.2f} rad/s² per tick",
            fontsize=9,
        )
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("time since the stream started [s]")
    fig.suptitle("FR3, 5 x 0.04 s buffer at 25 Hz, sent 0-30 ms after each sample (lockstep)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {timing: runs[timing]["figures"] for timing in runs}


# -- realtime: the benchmark -----------------------------------------------------------------------
def realtime_stream(
    d: Any, rate: float, form: str, seconds: float, model: Any, index: int = 0, stall: float = 0.0
):
    """One FR3 stream (``rate`` Hz, ``form`` ``durations`` or ``times``) against the spawned daemon
    ``d`` (:func:`wosplan.bench._common.spawn_daemon`) from the cell's home; figures plus the cache
    counters' rates. ``model``: the FR3's RobotModel; ``index`` shifts the poses so that the IK
    cache starts cold. ``stall`` [s]: the client stalls once that long, 2 s into the stream (the
    requests due meanwhile then follow at once)."""
    import httpx
    from websockets.sync.client import connect

    from wosplan.bench._common import paced, parse_metrics, summarize

    def counters() -> dict[str, float]:
        text = httpx.get(d.url + "/metrics", timeout=10).text
        out: dict[str, float] = {}
        for name, labels, value in parse_metrics(text):
            if labels.get("robot") == "fr3" and name.endswith(("_cache_hits_total", "_cache_misses_total")):
                out[name] = value
        return out

    with httpx.Client(base_url=d.url, timeout=30) as http:

        def move_to(kind: str, waypoint: dict[str, Any], what: str) -> None:
            body = {"waypoints": [waypoint], "on_infeasible": "stretch"}
            r = http.post(f"/v1/robots/fr3/rt-move-{kind}", json=body)
            if r.status_code != 200:
                raise WosplanError(f"moving fr3 {what}: {r.status_code} {r.text[:300]}")
            time.sleep(r.json()["duration"] + 0.3)

        # every stream from the cell's home: where one ends, the next would start further out
        move_to("joint", {"q": [float(v) for v in model.config.home], "duration": 1.5}, "home")
        home = model.pose_list(np.asarray(http.get("/v1/robots/fr3/state").json()["q_ref"]))
        if index:
            # no pose of an earlier stream (the IK cache starts cold), and the stream still starts
            # where the arm stands, as an operator's does: a first pose millimetres away from a
            # resting arm would be a jump, not teleoperation
            home[0] += 1e-3 * index
            move_to("cartesian", {"pose": home, "duration": 0.5}, "to the stream's start")
        # the robot clock against this process's perf_counter: the midpoint of the quickest of a
        # few round trips (docs/api.md, clock mapping)
        trips = []
        for _ in range(7):
            a = time.perf_counter()
            robot_now = http.get("/v1/clock").json()["time"]
            b = time.perf_counter()
            trips.append((b - a, robot_now - 0.5 * (a + b)))
        offset = min(trips)[1]
    lat: list[float] = []
    replies: list[dict[str, Any]] = []
    # the steady part's first counters come from a thread of their own: a scrape inline (a new
    # connection, the text, its parsing) would hold the stream's next request back, and the daemon
    # would then drop its oldest waypoints. (The daemon still renders /metrics on its event loop,
    # and the parsing shares this process's GIL, as any monitoring scrape would.)
    scrape: Future[dict[str, float]] | None = None
    start = time.perf_counter() + 0.05
    with ThreadPoolExecutor(1, thread_name_prefix="counters") as pool:
        with connect(d.ws_url, max_size=None) as ws:
            for k, t_k in paced(rate, seconds):
                if k == round(STEADY_FROM * rate):
                    scrape = pool.submit(counters)
                if stall and k == round(2.0 * rate):
                    time.sleep(stall)
                delay = TS_DELAY if form == "times" else None
                payload = stream_payload(home, k, rate, SPACING, delay=delay, t0=start + offset)
                msg = {"id": k, "robot_id": "fr3", "type": "rt-move-cartesian", "payload": payload}
                text = json.dumps(msg)
                s = time.perf_counter()
                ws.send(text)
                reply = json.loads(ws.recv(timeout=30))
                lat.append((time.perf_counter() - s) * 1e3)
                replies.append(reply)
                del t_k
        t_end = time.perf_counter() + offset
        # (a failed or stuck scrape raises: rates over the daemon's whole life would pass for the stream's)
        c0 = {} if scrape is None else scrape.result(timeout=30)
    c1 = counters()
    time.sleep(0.3)
    data = httpx.get(d.url + f"/v1/robots/fr3/trace?last={seconds + 2.0:.3f}", timeout=30).json()
    trace = {k: np.asarray(v, dtype=float) for k, v in data.items()}
    figs = stream_figures(replies, trace, model.fk_position, home, start + offset, t_end)
    figs["reply"] = summarize(lat)

    def rate_of(kind: str) -> float:
        h = c1.get(f"wosplan_{kind}_cache_hits_total", 0) - c0.get(f"wosplan_{kind}_cache_hits_total", 0)
        m = c1.get(f"wosplan_{kind}_cache_misses_total", 0) - c0.get(f"wosplan_{kind}_cache_misses_total", 0)
        return h / (h + m) if h + m else math.nan

    figs["structure_hits"] = rate_of("plan")
    figs["ik_hits"] = rate_of("ik")
    return figs


def run(
    seconds: float = 5.0,
    rates: tuple[float, ...] = RATES,
    cpu_latency: int | None = None,
    rt_priority: int | None = None,
) -> dict[str, Any]:
    """The echo floor, then both daemons' streams; one JSON-ready dict. ``cpu_latency`` [us]:
    hold that PM QoS request over the whole run (machine-wide: floor and daemons alike).
    ``rt_priority``: the daemons run with ``--rt-priority`` N, and this process's clients and the
    echo server's event loop at the daemon's event-loop priority (N - 2)."""
    from wosplan.bench._common import realtime_clients
    from wosplan.runtime.latency import CpuLatencyRequest

    with realtime_clients(rt_priority) as prio:
        if cpu_latency is None:
            return _run(seconds, rates, None, rt_priority, prio)
        with CpuLatencyRequest(cpu_latency) as req:
            if not req.active:
                raise WosplanError(f"--cpu-latency {cpu_latency}: {req.reason}")
            return _run(seconds, rates, cpu_latency, rt_priority, prio)


def _run(
    seconds: float, rates: tuple[float, ...], cpu_latency: int | None, rt: int | None, client_prio: int | None
) -> dict[str, Any]:
    from wosplan.bench import echo
    from wosplan.bench._common import machine_info, spawn_daemon
    from wosplan.config import load_cell
    from wosplan.kinematics.model import RobotModel

    model = RobotModel(load_cell().robot("fr3"))
    out: dict[str, Any] = {"machine": machine_info(), "seconds": seconds, "floor": {}, "streams": {}}
    out["cpu_latency_us"] = cpu_latency
    out["rt_priority"], out["client_priority"] = rt, client_prio
    for rate in rates:
        out["floor"][f"{rate:g}"] = echo.run(min(seconds, 3.0), rate, client_prio)["ws"]
    rt_args = () if rt is None else ("--rt-priority", str(rt))
    for timing in ("grid", "paper"):
        with spawn_daemon(extra_args=("--stream-timing", timing, *rt_args)) as d:
            realtime_stream(d, 25.0, "durations", 0.6, model)  # warm-up
            for rate in rates:
                for form in ("durations", "times"):
                    key = f"{timing} {rate:g}hz {form}"
                    n = len(out["streams"]) + 1
                    out["streams"][key] = realtime_stream(d, rate, form, seconds, model, n)
    out["targets"] = _targets(out)
    return out


def _targets(r: dict[str, Any]) -> dict[str, Any]:
    """Each grid stream's figures against the issue's targets (``met`` per figure)."""
    out = {}
    for key, f in r["streams"].items():
        if not key.startswith("grid"):
            continue
        rate = key.split()[1][:-2]
        echo_p50 = r["floor"][rate]["p50_ms"]
        bound = (TS_DELAY if key.endswith("times") else N * SPACING) * 1e3 + TARGETS[
            "lag_slack_periods"
        ] * 10.0
        out[key] = {
            "reply_p50_x_echo": f["reply"]["p50_ms"] / echo_p50 <= TARGETS["reply_p50_x_echo"],
            "reply_p99_x_echo": f["reply"]["p99_ms"] / echo_p50 <= TARGETS["reply_p99_x_echo"],
            "plan_p50_ms": f["plan_p50_ms"] <= TARGETS["plan_p50_ms"],
            "plan_p99_ms": f["plan_p99_ms"] <= TARGETS["plan_p99_ms"],
            "stretched": f["stretched"] <= TARGETS["stretched_share"] * f["requests"],
            "refused": f["refused"] == 0,
            "lag": _within(f["lag_ms"], bound),
            "path_error": _within(f["path_error_mm"], TARGETS["path_error_m"] * 1e3),
        }
    return out


def _within(x: float, bound: float) -> bool | None:
    """``x <= bound``, or None (not measured) for NaN: a stream without a steady part has no lag."""
    return None if math.isnan(x) else x <= bound


def _steady_figure(x: float, width: int, spec: str) -> str:
    """A steady-part figure (lag, path error, qdd step) formatted by ``spec`` in ``width``, or
    ``n/a`` there when the stream had no steady part (NaN, see :func:`_steady_gap`)."""
    return f"{'n/a':>{width}s}" if math.isnan(x) else f"{x:{width}{spec}}"


def _steady_gap(seconds: float) -> str:
    """Why a stream of ``seconds`` has no lag, path error or qdd step."""
    why = f"a {seconds:g} s stream ends before it" if seconds <= STEADY_FROM else "no tick is in it"
    return (
        "n/a: lag, path error and qdd step are measured over a stream's steady part, "
        f"from {STEADY_FROM:g} s in; {why}"
    )


def format_text(r: dict[str, Any]) -> str:
    """One line per stream, beside the echo floor of its rate."""
    lines = [
        f"wosplan bench teleop: FR3 rt-move-cartesian streams, {N} x {SPACING:g} s buffer, "
        f"{r['seconds']:g} s each; machine {r['machine']['cpu']} ({r['machine']['cores']} cores); "
        + ("no CPU latency request" if r.get("cpu_latency_us") is None
           else f"CPU latency request {r['cpu_latency_us']} us held over floor and streams")
        + ("" if r.get("rt_priority") is None
           else f"; daemons at --rt-priority {r['rt_priority']}, clients and the echo server's "
           f"loop at " + ("normal priority" if r.get("client_priority") is None
                          else f"SCHED_FIFO {r['client_priority']}")),
    ]
    for rate, f in r["floor"].items():
        lines.append(f"  echo floor {rate} Hz: WS p50 {f['p50_ms']:.3f} ms, p99 {f['p99_ms']:.3f} ms")
    lines.append(
        f"  {'stream':<24s} {'reply p50':>9s} {'p99':>7s} {'x echo':>12s} {'plan p50':>8s} {'p99':>6s} "
        f"{'cpu p99':>7s} {'stretch':>7s} {'refus':>5s} {'lag ms':>6s} {'err mm':>6s} {'qdd step':>8s} "
        f"{'struct':>6s} {'ik':>5s}"
    )
    for key, f in r["streams"].items():
        echo_p50 = r["floor"][key.split()[1][:-2]]["p50_ms"]
        rep = f["reply"]
        lines.append(
            f"  {key:<24s} {rep['p50_ms']:9.3f} {rep['p99_ms']:7.3f} "
            f"{rep['p50_ms'] / echo_p50:5.1f}/{rep['p99_ms'] / echo_p50:5.1f}x "
            f"{f['plan_p50_ms']:8.3f} {f['plan_p99_ms']:6.3f} {f['plan_cpu_p99_ms']:7.3f} "
            f"{f['stretched']:3d}/{f['requests']:<3d} {f['refused']:5d} "
            f"{_steady_figure(f['lag_ms'], 6, '.0f')} {_steady_figure(f['path_error_mm'], 6, '.2f')} "
            f"{_steady_figure(f['qdd_step'], 8, '.2f')} "
            f"{f['structure_hits']:6.3f} {f['ik_hits']:5.3f}"
        )
    steady = ("lag_ms", "path_error_mm", "qdd_step")
    if any(math.isnan(f[k]) for f in r["streams"].values() for k in steady):
        lines.append("  " + _steady_gap(r["seconds"]))
    for key, f in r["streams"].items():
        if f["errors"]:
            lines.append(f"  {key} refusals: {f['errors']}")
    for key, t in r.get("targets", {}).items():
        missed = [k for k, ok in t.items() if ok is False]
        unmeasured = [k for k, ok in t.items() if ok is None]
        text = "all met" if not missed else "missed " + ", ".join(missed)
        if unmeasured:
            text = ("the rest met" if not missed else text) + "; not measured " + ", ".join(unmeasured)
        lines.append(f"  targets {key}: {text}")
    return "\n".join(lines)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Register ``teleop`` on a bench sub-parser set."""
    p = sub.add_parser(
        "teleop",
        help="FR3 teleoperation streams against a bare WebSocket echo, grid and paper timing",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=float, default=5.0, help="length of each stream [s] (default 5)")
    p.add_argument("--figure", metavar="PNG", help="draw qdd_ref of both timings (lockstep) instead")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--cpu-latency",
        metavar="US",
        type=int,
        help="hold a PM QoS CPU wake-up latency request of US microseconds over the whole run, echo "
        "floor included (what `wosplan serve --cpu-latency` holds; needs /dev/cpu_dma_latency)",
    )
    p.add_argument(
        "--rt-priority",
        metavar="N",
        type=int,
        help="run the daemons with --rt-priority N, and the clients and the echo floor's server at "
        "the daemon's event-loop priority (SCHED_FIFO N - 2; needs CAP_SYS_NICE)",
    )
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of ``wosplan bench teleop``; returns the exit code."""
    try:
        if args.figure:
            figs = figure(args.figure, max(args.seconds, 3.0))
            print(json.dumps(figs, indent=2) if args.json else _figure_text(args.figure, figs))
            return 0
        r = run(args.seconds, cpu_latency=args.cpu_latency, rt_priority=args.rt_priority)
    except WosplanError as exc:
        print(f"wosplan bench teleop: {exc.message}", file=sys.stderr)
        return 2
    print(json.dumps(r, indent=2) if args.json else format_text(r))
    return 0


def _figure_text(path: str, figs: dict[str, Any]) -> str:
    lines = [f"wrote {path} (lockstep, 25 Hz, duration form)"]
    for timing, f in figs.items():
        lines.append(
            f"  {timing:<5s} stretched {f['stretched']}/{f['requests']}, refused {f['refused']}, "
            f"lag {f['lag_ms']:.0f} ms, path error {f['path_error_mm']:.2f} mm, "
            f"largest qdd step {f['qdd_step']:.3f} rad/s^2, plan p50 / p99 {f['plan_p50_ms']:.3f} / "
            f"{f['plan_p99_ms']:.3f} ms (the clock waits while it plans)"
        )
    return "\n".join(lines)
