"""IK benchmark: time per pose from a nearby seed, per robot of the default cell.

Run: ``python benchmarks/bench_ik.py [--n 2000] [--sigma 0.05]``. Target: FR3 p50 <= 0.15 ms.

Three cases per robot:
  random  random in-limit configuration inside the workspace box, seed = q + N(0, sigma) rad;
  line    a 0.2 m line of 100 poses from home, each seeded with the previous solution (teleop-like);
  cached  the same poses again (teleoperation resends 4 of 5 poses): cache hits.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from wosplan.bench._common import summarize
from wosplan.config import load_cell
from wosplan.kinematics import IKSolver, RobotModel


def percentiles(times_s: list[float]) -> str:
    s = summarize(np.asarray(times_s) * 1e3)
    return f"p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms  max {s['max_ms']:.3f} ms"


def bench_robot(model: RobotModel, n: int, sigma: float, rng: np.random.Generator) -> None:
    solver = IKSolver(model)
    lim = model.config.limits
    cases = []
    while len(cases) < n:
        q = rng.uniform(lim.q_min, lim.q_max)
        R, p = model.fk_rp(q)
        if model.config.workspace.contains(p):
            cases.append((R, p, np.clip(q + rng.normal(0.0, sigma, model.dof), lim.q_min, lim.q_max)))
    for R, p, seed in cases[:50]:  # warm-up
        solver.solve(R, p, seed)
    solver.clear_cache()
    random_t = []
    for R, p, seed in cases:
        t0 = time.perf_counter()
        solver.solve(R, p, seed)
        random_t.append(time.perf_counter() - t0)
        solver.clear_cache()

    home = model.config.home
    R0, p0 = model.fk_rp(home)
    d = np.array([0.0, 1.0, -0.5]) / np.linalg.norm([0.0, 1.0, -0.5])
    line = [(R0, p0 + s * d) for s in np.linspace(0.0, 0.2, 100)]
    line_t, cached_t = [], []
    for store in (line_t, cached_t):
        seed = home
        for R, p in line:
            t0 = time.perf_counter()
            seed = solver.solve(R, p, seed)
            store.append(time.perf_counter() - t0)
    print(f"{model.config.id:6s} random (sigma {sigma} rad, n {n}): {percentiles(random_t)}")
    print(f"{'':6s} line (100 poses, 2 mm apart):     {percentiles(line_t)}")
    print(f"{'':6s} cached (same 100 poses again):    {percentiles(cached_t)}  hits {solver.cache_hits}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=2000, help="random poses per robot")
    ap.add_argument("--sigma", type=float, default=0.05, help="seed perturbation [rad]")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    for cfg in load_cell().robots:
        bench_robot(RobotModel(cfg), args.n, args.sigma, rng)


if __name__ == "__main__":
    main()
