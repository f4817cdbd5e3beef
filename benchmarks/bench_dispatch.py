"""Dispatcher timing benchmark: three simulated robots in real time, with a planning-like load.

For each control rate (100 Hz and 1 kHz by default) the default cell runs in real time with every
robot at that rate, while a background thread does planning-like work (numpy solves plus Python
loops, and a re-plan offered to every robot every 100 ms). Reported per rate, from the
dispatchers' traces (the actual tick times) and counters:

* mean period error [%]: (mean interval between executed ticks − 1/f_c) / (1/f_c);
* tick lateness p50 / p99 / max [ms]: actual tick time − its deadline k/f_c;
* missed ticks (more than one period late, skipped).

Targets (this 2-core machine): mean period within 0.1 %; p99 lateness ≤ 0.5 ms at 100 Hz
and ≤ 0.2 ms at 1 kHz. Usage: ``python benchmarks/bench_dispatch.py [--seconds 6] [--rates 100 1000]
[--no-load] [--switch-interval S] [--rt-priority N | --compare-rt N] [--json]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from wosplan.bench.floor import bare_loop
from wosplan.config.loader import load_cell
from wosplan.errors import RobotFaultError
from wosplan.runtime import DEFAULT_SWITCH_INTERVAL, CellRuntime

sys.path.append(str(Path(__file__).resolve().parents[1] / "tests"))  # the trajectory helper of the tests
from support.trajectories import quintic_from_state


def planning_load(rt: CellRuntime, stop: threading.Event, counters: dict[str, int]) -> None:
    """Planning-like work: dense solves and Python loops, and a small re-plan every 100 ms."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(120, 120)) + 120 * np.eye(120)
    b = rng.normal(size=120)
    next_plan = time.perf_counter()
    sign = 1.0
    while not stop.is_set():
        x = np.linalg.solve(A, b)
        rows = [[float(v) * k for v in x[:40]] for k in range(20)]  # Python-level matrix building
        counters["iterations"] += 1 if rows else 0
        if time.perf_counter() >= next_plan:
            next_plan += 0.1
            sign = -sign
            for robot_id, box in rt.boxes.items():
                try:
                    r = box.reserve(lead=0.02)
                    traj = quintic_from_state(r.time, r.state, r.state[0] + sign * 0.05, 0.5)
                    if box.offer(r, traj, f"{robot_id}-{counters['plans']}"):
                        counters["plans"] += 1
                    else:
                        counters["late_offers"] += 1
                except RobotFaultError:
                    counters["faults"] += 1


def run_rate(
    hz: float,
    seconds: float,
    load: bool,
    switch_interval: float | None,
    warmup: float = 0.5,
    rt_priority: int | None = None,
) -> dict:
    cell = load_cell(None)
    cell = dataclasses.replace(
        cell, robots=tuple(dataclasses.replace(r, control_hz=hz) for r in cell.robots)
    )
    counters = {"iterations": 0, "plans": 0, "late_offers": 0, "faults": 0}
    with CellRuntime(
        cell,
        clock_mode="realtime",
        trace_seconds=seconds + warmup + 5,
        switch_interval=switch_interval,
        rt_priority=rt_priority,
    ) as rt:
        stop = threading.Event()
        loader = threading.Thread(target=planning_load, args=(rt, stop, counters), name="bench-load")
        rt.start()
        if load:
            loader.start()
        time.sleep(warmup)
        t_start = rt.clock.now()
        missed0 = {k: d.missed_ticks for k, d in rt.dispatchers.items()}
        phys_missed0 = rt.world.missed_steps
        time.sleep(seconds)
        t_end = rt.clock.now()
        stop.set()
        if load:
            loader.join()
        robots = {}
        for robot_id, d in rt.dispatchers.items():
            tr = d.trace.arrays()
            t = tr["t"][(tr["t"] >= t_start) & (tr["t"] <= t_end)]
            deadlines = np.floor(t * hz + 1e-6) / hz
            late = (t - deadlines) * 1e3
            period = 1.0 / hz
            mean_period = float(np.mean(np.diff(t)))
            robots[robot_id] = {
                "ticks": int(t.size),
                "mean_period_error_pct": 100.0 * (mean_period - period) / period,
                "lateness_p50_ms": float(np.percentile(late, 50)),
                "lateness_p99_ms": float(np.percentile(late, 99)),
                "lateness_max_ms": float(late.max()),
                "missed_ticks": d.missed_ticks - missed0[robot_id],
                "histogram_p99_ms": d.metrics()["lateness_p99"] * 1e3,
                "fault": d.fault,
                "scheduling": d.scheduling,
            }
        physics_missed = rt.world.missed_steps - phys_missed0
    worst = {
        "mean_period_error_pct": max(abs(r["mean_period_error_pct"]) for r in robots.values()),
        "lateness_p99_ms": max(r["lateness_p99_ms"] for r in robots.values()),
        "lateness_max_ms": max(r["lateness_max_ms"] for r in robots.values()),
        "missed_ticks": sum(r["missed_ticks"] for r in robots.values()),
    }
    target_p99 = 0.5 if hz <= 100 else 0.2
    return {
        "control_hz": hz,
        "seconds": seconds,
        "load": load,
        "switch_interval_s": switch_interval,
        "rt_priority": rt_priority,
        "loadavg_1min": os.getloadavg()[0],
        "load_counters": counters,
        "physics_missed_steps": physics_missed,
        "robots": robots,
        "worst": worst,
        "targets": {"mean_period_error_pct": 0.1, "lateness_p99_ms": target_p99},
        "meets_targets": worst["mean_period_error_pct"] <= 0.1 and worst["lateness_p99_ms"] <= target_p99,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="measured seconds per rate")
    ap.add_argument("--rates", type=float, nargs="+", default=[100.0, 1000.0], help="control rates [Hz]")
    ap.add_argument("--no-load", action="store_true", help="without the planning-load thread")
    ap.add_argument("--switch-interval", type=float, default=DEFAULT_SWITCH_INTERVAL,
                    help="GIL switch interval while running [s]; 0 = leave CPython's 5 ms")
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="SCHED_FIFO priority of the dispatcher threads (physics one below); default normal")
    ap.add_argument("--compare-rt", type=int, metavar="N", default=None,
                    help="run each rate twice, normal scheduling then SCHED_FIFO N, and print both")
    ap.add_argument("--json", action="store_true", help="print JSON only")
    args = ap.parse_args(argv)
    si = args.switch_interval or None
    # the machine's floor: the same wait and missed-tick rule with nothing else (wosplan.bench.floor)
    baseline = [bare_loop(hz, seconds=2.0) for hz in args.rates]
    prios = [None, args.compare_rt] if args.compare_rt is not None else [args.rt_priority]
    results = [
        run_rate(hz, args.seconds, not args.no_load, si, rt_priority=prio)
        for hz in args.rates
        for prio in prios
    ]
    out = {"cpus": os.cpu_count(), "loadavg_1min": os.getloadavg()[0], "bare_loop_baseline": baseline,
           "results": results}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{os.cpu_count()} CPUs, planning load {'on' if not args.no_load else 'off'}, "
          f"GIL switch interval {'5 ms (CPython default)' if si is None else f'{si * 1e3:g} ms'}")
    for b in baseline:
        print(f"bare sleep+spin loop at {b['control_hz']:.0f} Hz (machine baseline): p50 "
              f"{b['lateness_p50_ms']:.3f} ms, p99 {b['lateness_p99_ms']:.3f} ms, "
              f"max {b['lateness_max_ms']:.3f} ms, missed {b['missed_ticks']}")
    for res in results:
        w = res["worst"]
        sched = "normal scheduling" if res["rt_priority"] is None else f"SCHED_FIFO {res['rt_priority']}"
        print(f"\n{res['control_hz']:.0f} Hz, {res['seconds']:.0f} s, 3 robots, {sched} "
              f"({next(iter(res['robots'].values()))['scheduling']}), load avg {res['loadavg_1min']:.1f} "
              f"(physics steps dropped: {res['physics_missed_steps']}; load: {res['load_counters']})")
        print(f"  {'robot':6} {'ticks':>6} {'period err %':>12} {'p50 ms':>8} {'p99 ms':>8} "
              f"{'max ms':>8} {'missed':>6}")
        for rid, r in res["robots"].items():
            print(f"  {rid:6} {r['ticks']:6d} {r['mean_period_error_pct']:12.4f} {r['lateness_p50_ms']:8.3f} "
                  f"{r['lateness_p99_ms']:8.3f} {r['lateness_max_ms']:8.3f} {r['missed_ticks']:6d}")
        print(f"  worst: period err {w['mean_period_error_pct']:.4f} % (target 0.1), p99 "
              f"{w['lateness_p99_ms']:.3f} ms (target {res['targets']['lateness_p99_ms']}), "
              f"-> {'MEETS' if res['meets_targets'] else 'MISSES'} targets")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
