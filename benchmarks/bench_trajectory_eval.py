"""Micro-benchmark of ``Trajectory.evaluate_into``, the 1 kHz dispatcher's hot path.

Run: ``python benchmarks/bench_trajectory_eval.py [--n 100000] [--dof 7] [--segments 5] [--json]``.
Reports p50 / p99 / max per call [us] for a planned trajectory, at random times inside it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from wosplan.bench._common import machine_info, summarize
from wosplan.planning.limits import JointLimits
from wosplan.planning.planner import Planner


def run(n: int, dof: int, segments: int, seed: int = 0) -> dict:
    """Time ``n`` calls of evaluate_into on a ``segments``-segment, ``dof``-joint plan [us]."""
    rng = np.random.default_rng(seed)
    lim = JointLimits(np.full(dof, -3.0), np.full(dof, 3.0), np.full(dof, 2.0), np.full(dof, 10.0))
    W = np.cumsum(rng.uniform(-0.05, 0.05, (segments, dof)), axis=0)
    traj = Planner(lim, control_hz=1000.0).plan(np.zeros((3, dof)), W, np.full(segments, 0.2),
                                                 policy="stretch").trajectory
    times = rng.uniform(traj.start_time, traj.end_time, n)
    out = np.empty((4, dof))
    for t in times[:1000]:  # warm-up
        traj.evaluate_into(float(t), out)
    dts = np.empty(n)
    clock = time.perf_counter
    for i, t in enumerate(times.tolist()):
        t0 = clock()
        traj.evaluate_into(t, out)
        dts[i] = clock() - t0
    s = summarize(dts * 1e3)
    us = {k.replace("_ms", "_us"): v * 1e3 if k.endswith("_ms") else v for k, v in s.items()}
    return {"bench": "trajectory_eval", "machine": machine_info(), "dof": dof, "segments": segments, **us}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000, help="timed calls")
    ap.add_argument("--dof", type=int, default=7)
    ap.add_argument("--segments", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    r = run(args.n, args.dof, args.segments)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        m = r["machine"]
        print(f"Trajectory.evaluate_into, {r['dof']} joints, {r['segments']} segments, {r['n']} calls "
              f"({m['cpu']}, Python {m['python']}, numpy {m['numpy']})")
        print(f"p50 {r['p50_us']:.2f} us  p99 {r['p99_us']:.2f} us  max {r['max_us']:.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
