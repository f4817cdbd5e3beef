"""A full collection of the daemon's start-up heap, unfrozen against frozen, in one run.

A collection holds the GIL from start to end: it is a pause of every Python thread at once, the
dispatchers and a driver's own control loop included (:mod:`wosplan.runtime.heap`). This bench
builds what ``wosplan serve`` builds before it serves (the default cell on the realtime clock, its
services, the app and the server's protocol modules) and times ``repeats`` full collections
(``gc.collect()``) of that heap. It then calls :func:`~wosplan.runtime.heap.freeze_startup_heap`
as ``serve`` does, serves the app under uvicorn (its lifespan starts the cell), lets a client in a
child process stream ``seconds`` of FR3 teleoperation at 25 Hz through the HTTP route (the
bench's operator path, ``tail``), and times ``repeats`` more while the daemon still serves: what a
collection walks once the daemon has worked (its threads, the server, motion records,
trajectories, caches, the trace). The floor is the unfrozen collection, before any of that work
existed (so the ratio, what the freeze leaves of the pause, errs against the freeze). Figures are
medians [ms], with the objects the collector tracks.

Usage: ``python -m wosplan.bench.heap [--repeats 5] [--seconds 10] [--json]``, in a process of
its own (``wosplan bench report`` runs it so), since the heap measured is the process's.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import subprocess
import sys
import time
from typing import Any

__all__ = ["format_text", "main", "run"]


def _collections(repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        gc.collect()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _client(url: str, seconds: float) -> int:
    """Stream FR3 requests at 25 Hz for ``seconds`` to the daemon at ``url`` (the bench's child
    process: a daemon's clients are none of its heap); the requests answered."""
    import httpx

    from wosplan.bench._common import paced
    from wosplan.bench.teleop import SPACING
    from wosplan.bench.teleop_path import stream_payload

    rate = 25.0
    with httpx.Client(base_url=url, timeout=30) as client:
        home = client.get("/v1/robots/fr3/state").json()["pose"]
        n = 0
        for k, _t in paced(rate, seconds):
            body = stream_payload(home, k, rate, SPACING, delay=None)
            n += client.post("/v1/robots/fr3/rt-move-cartesian", json=body).status_code == 200
        return n


def run(repeats: int = 5, seconds: float = 10.0) -> dict[str, Any]:
    """Build the daemon's start-up objects, time full collections, freeze, serve a stream, time
    them again while the daemon still runs."""
    from wosplan.config import load_cell
    from wosplan.runtime.heap import freeze_startup_heap
    from wosplan.server.app import create_app
    from wosplan.server.config import ServerSettings
    from wosplan.server.run import serve_in_thread, uvicorn_config
    from wosplan.service.cell import CellService
    from wosplan.service.robot import ServiceLimits

    if gc.get_freeze_count():
        raise RuntimeError("the heap is frozen already: run this bench in a process of its own")
    cell = CellService(load_cell(), clock_mode="realtime", limits=ServiceLimits())
    try:
        app = create_app(cell, owns_cell=True)
        settings = ServerSettings(log_level="warning")
        uvicorn_config(app, settings).load()  # as serve loads its server's before the freeze
        gc.collect()  # what building left unreachable: not part of a steady heap's pause
        tracked = len(gc.get_objects())
        unfrozen = _collections(repeats)
        heap = freeze_startup_heap()
        with serve_in_thread(app, settings) as srv:
            cmd = [sys.executable, "-m", "wosplan.bench.heap", "--client", srv.url]
            cmd += ["--seconds", f"{seconds:g}"]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 120, check=True)
            answered = int(done.stdout.strip().splitlines()[-1])
            tracked_after = len(gc.get_objects())
            frozen = _collections(repeats)  # (the daemon still serving: its threads and server too)
        del app
    finally:
        gc.unfreeze()
        cell.stop()
    return {
        "repeats": repeats,
        "stream_seconds": seconds,
        "requests_answered": answered,
        "tracked": tracked,
        "tracked_frozen": tracked_after,
        "frozen_objects": heap.frozen,
        "unfrozen_ms": statistics.median(unfrozen),
        "frozen_ms": statistics.median(frozen),
        "unfrozen_max_ms": max(unfrozen),
        "frozen_max_ms": max(frozen),
    }


def format_text(r: dict[str, Any]) -> str:
    ratio = r["frozen_ms"] / r["unfrozen_ms"]
    stream = f"{r['stream_seconds']:g} s of 25 Hz stream ({r['requests_answered']} requests answered)"
    return (
        f"full collection of the daemon's start-up heap, median of {r['repeats']}:\n"
        f"  unfrozen {r['unfrozen_ms']:8.3f} ms (max {r['unfrozen_max_ms']:.3f}),"
        f" {r['tracked']} objects tracked\n"
        f"  frozen, after {stream}:\n"
        f"           {r['frozen_ms']:8.3f} ms (max {r['frozen_max_ms']:.3f}), {r['tracked_frozen']} objects"
        f" tracked, {r['frozen_objects']} frozen\n"
        f"  frozen / unfrozen: {ratio:.4f}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m wosplan.bench.heap", description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=10.0, help="stream length after the freeze [s]")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--client", metavar="URL", help=argparse.SUPPRESS)  # (the stream's child process)
    args = ap.parse_args(argv)
    if args.client:
        print(_client(args.client, args.seconds))
        return 0
    r = run(args.repeats, args.seconds)
    print(json.dumps(r) if args.json else format_text(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
