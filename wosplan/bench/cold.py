"""Warm against cold: the same request work back-to-back and after the thread has slept.

A teleop request arrives after 20-40 ms of idle (25-50 Hz), and on a shared VM the first
~100 µs of work after an idle gap can run many times slower than the same work back-to-back
(caches, TLBs and branch predictors refilled after the vCPU halted or another tenant ran). This
bench times real request steps - the schema validation of a 5-waypoint ``rt-move-cartesian``
body, the IK of its 5 poses from the previous solution, and ``Planner.solve`` with new durations -
back-to-back (warm), then after sleeps of 1, 5, 20 and 40 ms, in one process with nothing else
running (after a warm-up pass; new durations in every pass). Figures are medians per step and of
the per-request total; the ratio of the total to warm is what idling costs every streamed request
on this machine. Usage: ``python -m wosplan.bench.cold [--robot fr3] [--samples 200] [--json]``
(also ``python benchmarks/bench_cold.py``); ``wosplan bench e2e`` runs a short one first and
prints it beside its latency targets.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time

import numpy as np
import pinocchio as pin

from wosplan.bench._common import robot_config
from wosplan.errors import ValidationError
from wosplan.kinematics import IKSolver, RobotModel
from wosplan.planning import Planner, limit_blas_threads
from wosplan.server.schemas import MoveCartesianBody, parse

__all__ = ["SLEEPS_MS", "format_text", "run"]

#: Idle gaps before each request [ms]; 0 is the warm (back-to-back) row.
SLEEPS_MS = (0.0, 1.0, 5.0, 20.0, 40.0)


def _requests(robot_id: str, n: int):
    """n teleop-like requests: a body, its poses, and planner inputs with new durations each."""
    robot = robot_config(robot_id)  # UnknownRobotError naming the known ones
    model = RobotModel(robot)
    R0, p0 = model.fk_rp(robot.home)
    rpy = [float(v) for v in pin.rpy.matrixToRpy(R0)]
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        t = 0.04 * k
        w = [0.8 * (t + 0.04 * j) for j in range(5)]
        poses = [p0 + np.array([0.0, 0.05 * math.sin(a), 0.05 * (math.cos(a) - 1.0)]) for a in w]
        body = {
            "waypoints": [{"pose": [*map(float, p), *rpy], "duration": 0.04} for p in poses],
            "on_infeasible": "tail",
        }
        out.append((body, [(R0, p) for p in poses], 0.04 * rng.uniform(0.8, 1.2, 5)))
    return robot, model, out


def run(robot_id: str = "fr3", samples: int = 200, sleeps_ms: tuple[float, ...] = SLEEPS_MS) -> dict:
    """Time the steps ``samples`` times per idle gap in ``sleeps_ms`` [ms] (0 first: the warm row)."""
    if not sleeps_ms or sleeps_ms[0] != 0.0:
        raise ValidationError("sleeps_ms must start with 0 (the warm row)", field="sleeps_ms")
    if any(not (b > a and math.isfinite(b)) for a, b in itertools.pairwise(sleeps_ms)):
        raise ValidationError(f"sleeps_ms must increase strictly, got {list(sleeps_ms)}", field="sleeps_ms")
    if samples < 1:
        raise ValidationError(f"samples must be at least 1, got {samples}", field="samples", value=samples)
    limit_blas_threads()
    robot, model, reqs = _requests(robot_id, samples)
    ik = IKSolver(model)
    planner = Planner(robot.limits, degree=robot.degree, control_hz=robot.control_hz)
    init = np.zeros((3, robot.dof))
    init[0] = robot.home
    rows = {}
    rng = np.random.default_rng(2)
    for sleep_ms in (None, *sleeps_ms):  # None: a warm-up pass (caches, first structures), not kept
        steps: dict[str, list[float]] = {"validate": [], "ik": [], "plan": [], "total": []}
        seed = np.asarray(robot.home, dtype=float)
        ik.clear_cache()
        for body, targets, D in reqs:
            if sleep_ms:
                time.sleep(sleep_ms / 1e3)
            Dk = D * (1.0 + 1e-6 * rng.uniform(size=D.size))  # new durations in every pass
            init[0] = seed  # from rest at the previous request's first waypoint
            t0 = time.perf_counter()
            parse(MoveCartesianBody, body)
            t1 = time.perf_counter()
            W = ik.solve_path(targets, seed)
            t2 = time.perf_counter()
            planner.solve(init, W, Dk, policy="tail")
            t3 = time.perf_counter()
            for key, dt in (("validate", t1 - t0), ("ik", t2 - t1), ("plan", t3 - t2), ("total", t3 - t0)):
                steps[key].append(dt)
            seed = W[0]
        if sleep_ms is not None:
            rows[sleep_ms] = {k: float(np.median(v) * 1e3) for k, v in steps.items()}
    warm = rows[0.0]["total"]
    return {
        "robot": robot_id,
        "samples": samples,
        "p50_ms": {f"{k:g}": v for k, v in rows.items()},
        "ratio_to_warm": {f"{k:g}": v["total"] / warm for k, v in rows.items()},
    }


def format_text(r: dict) -> str:
    """The table of :func:`run`'s result."""
    lines = [
        f"{r['robot']}, {r['samples']} requests per row, p50 per step [ms] (one process, nothing else)",
        f"  {'idle before':>12} {'validate':>9} {'ik':>8} {'plan':>8} {'total':>8} {'x warm':>7}",
    ]
    for k, v in r["p50_ms"].items():
        label = "none (warm)" if k == "0" else f"{k} ms"
        lines.append(
            f"  {label:>12} {v['validate']:9.3f} {v['ik']:8.3f} {v['plan']:8.3f} {v['total']:8.3f} "
            f"{r['ratio_to_warm'][k]:7.2f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m wosplan.bench.cold", description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="fr3")
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    r = run(args.robot, args.samples)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(format_text(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
