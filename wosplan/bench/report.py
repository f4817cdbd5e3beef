"""``wosplan bench report [--quick]``: the one dated benchmark table, ``docs/benchmarks.md``.

Runs the headline benches one after the other on this machine and prints each speed figure beside
its floor measured in the same run, as a ratio:

* the planner (``wosplan bench qp``) against the paper's literal method (absolute-time monomials,
  one fresh OSQP problem per joint per request) on the same requests;
* the daemon's replies (``wosplan bench e2e``, daemon in a child process) against a bare
  FastAPI/uvicorn echo (``wosplan bench echo``) with the same clients, frame size and pacing;
* the dispatchers' tick lateness and missed ticks against a bare fixed-rate loop in a process of
  its own over the same window (:mod:`wosplan.bench.floor`);
* the request's own steps after a stream's idle gap against the same steps back-to-back
  (:mod:`wosplan.bench.cold`);
* the FR3 streams on a loaded machine with a client stall (:mod:`wosplan.bench.teleop_load`)
  against the echo under the same load and the paper's timing under it;
* a full garbage collection of the daemon's heap once its start-up heap is frozen, after a
  stream, against the same collection unfrozen (:mod:`wosplan.bench.heap`, in a child process).

``--quick`` (about a minute) runs fewer samples and shorter scenarios than the default (a few
minutes), and not the loaded streams. The table is rewritten whole; the figures of earlier runs are not kept.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from wosplan.bench._common import machine_info, strict_json
from wosplan.errors import WosplanError

__all__ = ["DEFAULT_OUTPUT", "add_parser", "render", "rows", "run", "run_cli"]

#: Where the table goes unless ``--output`` says otherwise (relative to the working directory).
DEFAULT_OUTPUT = "docs/benchmarks.md"
#: The e2e scenarios the table uses.
SCENARIOS = ("offline", "interruptible", "teleop_ws", "teleop_http", "three_robots")


def run(quick: bool = False) -> dict[str, Any]:
    """Run the benches; every result in one dict (``qp``, ``echo``, ``e2e``, ``machine``, ...)."""
    from wosplan.bench import e2e, echo, qp, teleop, teleop_load

    seconds = 2.0 if quick else 5.0
    cfg = qp.QPBenchConfig(
        samples=100 if quick else 400,
        ruckig_samples=100 if quick else 1000,
        binding_samples=30 if quick else 100,
    )
    out: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "command": "wosplan bench report" + (" --quick" if quick else ""),
        "machine": machine_info(),
        "loadavg_start": list(os.getloadavg()),
    }
    out["qp"] = qp.public(qp.run(cfg))
    # the echo right before the daemon, same pacing, so both see the machine in the same state
    out["echo"] = echo.run(seconds)
    out["e2e"] = e2e.public(e2e.run(seconds, scenarios=SCENARIOS))
    # issue 19's streams: grid against the paper's timing, each beside its own echo floor
    out["teleop"] = teleop.run(seconds, rates=(25.0,) if quick else teleop.RATES)
    if not quick:  # the same streams once each under CPU hogs with a client stall
        out["teleop_load"] = teleop_load.run(teleop_load.LOAD, seconds, reps=1)
    out["heap"] = _heap(seconds)
    out["loadavg_end"] = list(os.getloadavg())
    return out


def _heap(seconds: float) -> dict[str, Any]:
    """:mod:`wosplan.bench.heap` in a process of its own: the heap it measures is its process's."""
    cmd = [sys.executable, "-m", "wosplan.bench.heap", "--json", "--seconds", f"{2 * seconds:g}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
    if done.returncode != 0:
        raise WosplanError(f"python -m wosplan.bench.heap failed: {done.stderr[-500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _ms(x: float | None) -> str:
    if x is None:
        return "–"
    return f"{x * 1e3:.1f} µs" if x < 0.1 else f"{x:.3g} ms"


def _ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None or b <= 0:
        return "–"
    r = a / b
    return f"{r:.3g}×" if r >= 0.1 else f"1/{b / a:.0f}" if a > 0 else "0"


def rows(r: dict[str, Any]) -> list[tuple[str, str, str, str, str]]:
    """``(what, wosplan, floor, floor figure, wosplan / floor)`` of every line of the table."""
    out: list[tuple[str, str, str, str, str]] = []

    def pair(what: str, ours_ms: float | None, floor: str, floor_ms: float | None) -> None:
        out.append((what, _ms(ours_ms), floor, _ms(floor_ms), _ratio(ours_ms, floor_ms)))

    def timing(
        what: str, ours: Any, floor: str, floor_s: Any, keys: tuple[str, ...] = ("p50", "p99")
    ) -> None:
        if ours and floor_s:
            for k in keys:
                pair(f"{what}, {k}", ours[f"{k}_ms"], floor, floor_s[f"{k}_ms"])

    q = r["qp"]
    sc = q["scenario"]
    paper = "paper's method, same requests"
    stream = f"plan, {sc['robot']}, {sc['waypoints']} waypoints at {sc['rate_hz']:g} Hz"
    timing(f"{stream}, durations seen before", q["plan"], paper, q["baseline"])
    timing(
        f"{stream}, new durations every request",
        q["new_durations"]["plan"],
        "paper's method, the stream above",
        q["baseline"],
    )
    bd = q.get("binding")
    if bd:
        what = f"plan, a limit binds ({bd['samples']} {sc['robot']} requests, {bd['default']})"
        timing(what, bd[bd["default"]], paper, bd.get("baseline"))
    rk = q.get("ruckig")
    if rk:
        what = f"rest-to-rest single target, {rk['dof']} joints, p50"
        pair(what, rk["ours_p50_ms"], "ruckig, same targets", rk["ruckig_p50_ms"])
    e, echo = r["e2e"], r["echo"]
    ws, http = "bare FastAPI/uvicorn echo, WebSocket", "bare FastAPI/uvicorn echo, HTTP"
    if e.get("teleop_ws"):
        timing("fr3 teleop reply, WebSocket, 5 poses at 25 Hz", e["teleop_ws"]["latency"], ws, echo["ws"])
    if e.get("teleop_http"):
        timing("fr3 teleop reply, HTTP keep-alive", e["teleop_http"]["latency"], http, echo["http"])
    for rid, f in (e.get("three_robots") or {}).get("robots", {}).items():
        timing(f"{rid} teleop reply, three robots streamed at once", f["latency"], ws, echo["ws"], ("p50",))
    if e.get("interruptible"):
        what = "fr3 interruptible move reply (1 waypoint, HTTP)"
        timing(what, e["interruptible"]["latency"], http, echo["http"], ("p50",))
    for key, n in (e.get("offline") or {}).get("waypoints", {}).items():
        what = f"fr3 offline {key} reply ({n} waypoints, HTTP, stretch)"
        timing(what, e["offline"][key]["latency"], http, echo["http"], ("p50",))
    mc = e.get("machine_cold")
    if mc:
        what = f"fr3 request steps (validate, IK, plan) after {mc['idle_ms']:g} ms idle, p50"
        pair(what, mc["cold_ms"], "the same steps back-to-back", mc["warm_ms"])
    tel = r.get("teleop") or {}
    for key, f in (tel.get("streams") or {}).items():
        timing_kind, rate, form = key.split()
        floor_ws = (tel.get("floor") or {}).get(rate.removesuffix("hz"))
        what = f"fr3 stream, {rate.removesuffix('hz')} Hz, {form} form, {timing_kind} timing"
        if floor_ws:
            timing(f"{what}: reply", f["reply"], ws, floor_ws)
            # the target's own form (issue 19: p99 <= 5x the echo's p50)
            pair(f"{what}: reply p99 against the echo's p50", f["reply"]["p99_ms"], f"{ws}, p50",
                 floor_ws["p50_ms"])  # fmt: skip
        out.append(
            (
                f"{what}: plan p50 / p99 (its CPU p99), stretched, refused, lag",
                f"{_ms(f['plan_p50_ms'])} / {_ms(f.get('plan_p99_ms'))} ({_ms(f.get('plan_cpu_p99_ms'))}), "
                f"{f['stretched']}/{f['requests']}, {f['refused']}, {f['lag_ms']:.0f} ms",
                "targets (issue 19; reply p50 <= 2x, p99 <= 5x the echo's p50)",
                "0.3 / 1 ms, <= 2 %, 0, <= 220 ms",
                "–",
            )
        )
    _load_rows(r.get("teleop_load") or {}, pair, out)
    hp = r.get("heap")
    if hp:
        what = (
            f"full garbage collection (every thread paused), start-up heap frozen, after a "
            f"{hp['stream_seconds']:g} s stream: {hp['tracked_frozen']} objects walked"
        )
        floor = f"the same collection unfrozen: {hp['tracked']} objects"
        pair(what, hp["frozen_ms"], floor, hp["unfrozen_ms"])
    for name in ("teleop_ws", "three_robots"):
        res = (e.get(name) or {}).get("resources") or {}
        fl = res.get("floor")
        if not fl or not fl.get("ticks"):
            continue
        loop = f"bare {fl['control_hz']:g} Hz loop, same window"
        f_all = fl["ticks"] + fl["missed_ticks"]
        for rid, d in res["dispatch"].items():
            pair(f"{rid} tick lateness during {name}, p99", d["lateness_p99_ms"], loop, fl["lateness_p99_ms"])
            d_all = d["ticks"] + d["missed_ticks"]
            share = _ratio(d["missed_ticks"] / max(d_all, 1), fl["missed_ticks"] / max(f_all, 1))
            out.append(
                (
                    f"{rid} missed ticks during {name}",
                    f"{d['missed_ticks']} of {d_all}",
                    loop,
                    f"{fl['missed_ticks']} of {f_all}",
                    share,
                )
            )
    return out


def _load_rows(tl: dict[str, Any], pair: Any, out: list) -> None:
    """Rows of :mod:`wosplan.bench.teleop_load`: each grid stream's reply beside the echo under the
    same load, and its stretches and path error beside the paper's timing under it."""
    ld = tl.get("load")
    if not ld:
        return
    streams = tl.get("streams") or {}
    for key, f in streams.items():
        timing_kind, rate, form, rep = key.split()
        paper = streams.get(f"paper {rate} {form} {rep}")
        if timing_kind != "grid" or rep != "#1" or paper is None:
            continue
        hz = rate.removesuffix("hz")
        what = (
            f"fr3 stream, {hz} Hz, {form} form, {ld['hogs']:g} CPU hogs at "
            f"{ld['busy_ms'] / ld['period_ms']:.0%}, one {ld['stall']:g} s client stall"
        )
        floor = tl["floor"][hz]
        for k in ("p50", "p99"):
            pair(f"{what}: reply, {k}", f["reply"][f"{k}_ms"], "bare echo under the same hogs, p50",
                 floor["p50_ms"])  # fmt: skip
        out.append(
            (
                f"{what}: stretched, path error, lag",
                f"{f['stretched']}/{f['requests']}, {f['path_error_mm']:.1f} mm, {f['lag_ms']:.0f} ms",
                "paper's timing, same load and stall",
                f"{paper['stretched']}/{paper['requests']}, {paper['path_error_mm']:.1f} mm, "
                f"{paper['lag_ms']:.0f} ms",
                _ratio(f["path_error_mm"], paper["path_error_mm"]),
            )
        )


def render(r: dict[str, Any]) -> str:
    """The markdown of ``docs/benchmarks.md``."""
    m = r["machine"]
    load = " ".join(f"{x:.2f}" for x in r["loadavg_start"])
    lines = [
        "# Benchmarks",
        "",
        f"Produced by `{r['command']}` on {r['date']}; rerun it to replace this file (it is written",
        "whole, nothing here is edited by hand). Every speed figure stands beside its floor, measured in",
        "the same run on the same machine, and the last column is wosplan's figure divided by the",
        "floor's. Compare ratios across machines, not milliseconds.",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}; Python {m['python']}, "
        f"numpy {m['numpy']}, scipy {m['scipy']}, osqp {m['osqp']}; load average {load} at the start.",
        "",
        "| what | wosplan | floor (same run) | floor | wosplan / floor |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in rows(r)]
    lines += [
        "",
        "Floors:",
        "",
        "* **paper's method**: `wosplan.planning.baseline`, the paper's planner implemented literally",
        "  (absolute-time monomials, one fresh OSQP problem per joint per request, OSQP's defaults), on",
        "  the same requests from the same states, in a pass of its own after wosplan's. It is what the",
        "  planner improves on, so that ratio is below 1. It has no cache, so new durations cost it the",
        "  same as the stream's.",
        "* **bare FastAPI/uvicorn echo** (`wosplan bench echo`): an app that answers the parsed JSON back,",
        "  served by uvicorn in a child process, timed with the same clients (`websockets.sync`,",
        "  `httpx`), frame size and 25 Hz pacing as the daemon's teleop scenarios, just before them.",
        "* **bare loop** (`python -m wosplan.bench.floor`): the dispatchers' wait and missed-tick rule",
        "  with nothing else, in a process of its own, over the same window as the scenario.",
        "* **back-to-back** (`python -m wosplan.bench.cold`): a streamed request arrives after an idle",
        "  gap; on a VM the first work after one runs slower than the same work back-to-back.",
        "* **unfrozen** (`python -m wosplan.bench.heap`): a full collection of what the daemon builds",
        "  at start-up, before `gc.freeze()` moves it out of the collector's walks, in the same process.",
        "* **under the same hogs** (`python -m wosplan.bench.teleop_load`): CPU hog processes beside the",
        "  daemon for the whole run and one client stall per stream; the echo is measured under them,",
        "  and the paper's timing (`--stream-timing paper`) streams under them too, in the same run.",
        "",
        "The full figures: `wosplan bench qp`, `wosplan bench e2e`, `wosplan bench echo` (each with",
        "`--json`); `wosplan bench tail` for how much later a stopped stream comes to rest;",
        "`python -m wosplan.bench.soak` for the load test in [reliability.md](reliability.md).",
        "",
    ]
    return "\n".join(lines)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Register ``report`` on a bench sub-parser set."""
    p = sub.add_parser(
        "report",
        help="run the headline benches and write docs/benchmarks.md",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--quick", action="store_true", help="fewer samples, shorter scenarios (about a minute)")
    p.add_argument(
        "--output",
        default=DEFAULT_OUTPUT,
        help=f"where to write the table (default {DEFAULT_OUTPUT}; - prints it)",
    )
    p.add_argument("--json", metavar="FILE", help="also write every figure of the run as JSON to FILE")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of ``wosplan bench report``; returns the exit code."""
    if args.output != "-" and not Path(args.output).parent.is_dir():
        print(
            f"wosplan bench report: no directory for {args.output} (run from the repository root "
            "or give --output)",
            file=sys.stderr,
        )
        return 2
    try:
        r = run(args.quick)
    except WosplanError as exc:
        print(f"wosplan bench report: {exc.message}", file=sys.stderr)
        return 2
    text = render(r)
    if args.output == "-":
        print(text)
    else:
        Path(args.output).write_text(text, encoding="utf-8")
        print(f"wrote {args.output}")
    if args.json:
        Path(args.json).write_text(json.dumps(strict_json(r), indent=1), encoding="utf-8")
    return 0
