"""FR3 teleop streams on a loaded machine: does a stream that falls behind catch up, or spiral?

Run: ``python benchmarks/bench_teleop_load.py [--hogs 2] [--busy-ms 30] [--period-ms 50]
[--stall 0.3] [--seconds 5] [--reps 2] [--json]`` (or ``python -m wosplan.bench.teleop_load``);
``wosplan bench report`` runs it once per stream (:data:`LOAD`).

``--hogs`` processes each spin ``--busy-ms`` of every ``--period-ms`` (60 % of a core each by
default) for the whole run, beside a real ``wosplan serve`` (realtime clock, its physics process
included): the daemon's planning thread waits for a CPU and replies come late. In every stream the
client also stalls once, ``--stall`` seconds 2 s in (the requests due meanwhile then follow at
once), as a client whose thread or link hiccups: the arm falls behind its buffer.

Streams: ``wosplan bench teleop``'s FR3 figure-eight, the last 5 samples 0.04 s apart, ``tail``,
25 Hz in the duration form and 50 Hz timestamped. Per stream and repetition: the WS reply p50 / p99
against the p50 of a bare FastAPI/uvicorn echo measured under the same hogs in the same run, the
daemon's plan time p50 / p99, requests stretched, waypoints planned without (due already, or
dropped because the arm was behind), the lag and the path error there (mean TCP distance to the
operator's path shifted by the lag; the stall's own deviation included). The same streams through a
daemon with ``--stream-timing paper`` (the paper's timing and fallbacks) run in the same run, as the
baseline. Figures move with the machine: compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from typing import Any

from wosplan.bench import echo
from wosplan.bench._common import machine_info, spawn_daemon
from wosplan.bench.teleop import realtime_stream
from wosplan.config import load_cell
from wosplan.kinematics.model import RobotModel

__all__ = ["LOAD", "STREAMS", "format_text", "main", "run"]

STREAMS = ((25.0, "durations"), (50.0, "times"))
#: The default load: two hogs at 60 % of a core each, one 0.3 s client stall per stream.
LOAD = {"hogs": 2, "busy_ms": 30.0, "period_ms": 50.0, "stall": 0.3}

_HOG = """
import sys, time
busy, period = float(sys.argv[1]) / 1e3, float(sys.argv[2]) / 1e3
while True:
    t = time.perf_counter()
    while time.perf_counter() - t < busy:
        pass
    time.sleep(max(0.0, period - busy))
"""


def run(load: dict[str, float], seconds: float, reps: int) -> dict[str, Any]:
    """The echo floor and both daemons' streams, every one under the same hogs (``load``: hogs,
    busy_ms, period_ms, stall)."""
    model = RobotModel(load_cell().robot("fr3"))
    hog = [sys.executable, "-c", _HOG, str(load["busy_ms"]), str(load["period_ms"])]
    procs = [subprocess.Popen(hog) for _ in range(int(load["hogs"]))]
    out: dict[str, Any] = {
        "machine": machine_info(),
        "load": load,
        "floor": {},
        "streams": {},
    }
    try:
        time.sleep(0.5)
        for rate, _ in STREAMS:
            out["floor"][f"{rate:g}"] = echo.run(min(seconds, 3.0), rate)["ws"]
        for timing in ("grid", "paper"):
            with spawn_daemon(extra_args=("--stream-timing", timing)) as d:
                realtime_stream(d, 25.0, "durations", 0.6, model)  # warm-up
                for rep in range(reps):
                    for rate, form in STREAMS:
                        n = len(out["streams"]) + 1
                        figs = realtime_stream(d, rate, form, seconds, model, n, load["stall"])
                        out["streams"][f"{timing} {rate:g}hz {form} #{rep + 1}"] = figs
    finally:
        for p in procs:
            p.kill()
            p.wait()
    return out


def format_text(r: dict[str, Any]) -> str:
    ld = r["load"]
    lines = [
        f"bench_teleop_load: {ld['hogs']:g} hogs at {ld['busy_ms']:g} of every {ld['period_ms']:g} ms, "
        f"one {ld['stall']:g} s stall per stream; "
        f"machine {r['machine'].get('cpu', '?')} ({r['machine'].get('cores', '?')} cores)"
    ]
    for rate, f in r["floor"].items():
        lines.append(f"  echo floor {rate} Hz, same hogs: WS p50 {f['p50_ms']:.3f}, p99 {f['p99_ms']:.3f} ms")
    lines.append(
        f"  {'stream':28s} {'reply p50':>9s} {'p99':>7s} {'x echo':>12s} {'plan p50':>8s} {'p99':>7s}"
        f" {'stretch':>8s} {'dropped':>7s} {'lag ms':>6s} {'err mm':>7s}"
    )
    for key, f in r["streams"].items():
        floor = r["floor"][key.split()[1].removesuffix("hz")]["p50_ms"]
        rep = f["reply"]
        lines.append(
            f"  {key:28s} {rep['p50_ms']:9.3f} {rep['p99_ms']:7.3f} "
            f"{rep['p50_ms'] / floor:5.1f}/{rep['p99_ms'] / floor:5.1f}x {f['plan_p50_ms']:8.3f} "
            f"{f['plan_p99_ms']:7.3f} {f['stretched']:4d}/{f['requests']:<3d} {f['dropped']:7d} "
            f"{f['lag_ms']:6.0f} {f['path_error_mm']:7.2f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hogs", type=int, default=LOAD["hogs"], help="CPU hog processes (default 2)")
    ap.add_argument("--busy-ms", type=float, default=LOAD["busy_ms"], help="each hog's busy time [ms]")
    ap.add_argument("--period-ms", type=float, default=LOAD["period_ms"], help="each hog's period [ms]")
    ap.add_argument("--stall", type=float, default=LOAD["stall"], help="the client's stall per stream [s]")
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each stream [s]")
    ap.add_argument("--reps", type=int, default=2, help="repetitions of each stream per daemon")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    load = {"hogs": a.hogs, "busy_ms": a.busy_ms, "period_ms": a.period_ms, "stall": a.stall}
    r = run(load, a.seconds, a.reps)
    print(json.dumps(r, indent=1, default=str) if a.json else format_text(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
