"""Plan time of ``linear`` mode against ``joint`` mode, and the deviation each leaves, in one run.

``python benchmarks/bench_linear.py [--reps N] [--robots fr3,lite6,ur5]``

The real service path: a lockstep :class:`~wosplan.service.CellService` (parked, so nothing but
the request runs), ``RobotService.move_cartesian`` on the robot's planning thread, for the 0.3 m
line of 7 waypoints (the first 0.15 m from the home pose, reached in 0.8 s, then 0.25 s per 5 cm),
from rest at home. The two modes alternate request by request, so both see the same machine load;
each request preempts the previous one at the same switch tick (the clock does not move), and the
IK cache is cleared before every request so both pay their IK. Reported per robot: median and p90
of the request time (IK + plan + offer) and the ratio linear / joint of the medians. Deviation:
FK of the planned trajectory at every control tick, distance to the straight segment of the tick's
time, largest over the motion (computed here, not taken from the answer).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from wosplan.config import load_cell
from wosplan.kinematics.model import RobotModel
from wosplan.service import CellService


def _line(home_pose: list[float]) -> list[tuple[list[float], float]]:
    A = np.array(home_pose[:3]) + np.array([0.0, -0.15, 0.0])
    out = []
    for i in range(7):
        p = A + np.array([0.0, 0.05 * i, 0.0])
        out.append(([*p, *home_pose[3:]], 0.8 if i == 0 else 0.25))
    return out


def _deviation(model: RobotModel, traj, start_pose, wps) -> tuple[float, float]:
    """Largest distance [m] over the whole motion, and over the line (from waypoint 0 on)."""
    hz = model.config.control_hz
    ts = traj.start_time + np.arange(round(traj.duration * hz) + 1) / hz
    Q = traj.sample(ts)[:, 0]
    P = np.array([model.fk_rp(q)[1] for q in Q])
    ends = traj.start_time + np.cumsum([d for _, d in wps])
    pts = [np.asarray(start_pose[:3])] + [np.asarray(p[:3]) for p, _ in wps]
    seg = np.minimum(np.searchsorted(ends, ts - 1e-9), len(wps) - 1)
    worst = [0.0, 0.0]
    for i in range(len(wps)):
        a, b = pts[i], pts[i + 1]
        d = b - a
        Pi = P[seg == i]
        u = np.clip((Pi - a) @ d / max(float(d @ d), 1e-18), 0, 1)
        if len(Pi):
            dev = float(np.linalg.norm(Pi - (a + u[:, None] * d), axis=1).max())
            worst[0] = max(worst[0], dev)
            if i > 0:
                worst[1] = max(worst[1], dev)
    return worst[0], worst[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=30, help="requests per mode and robot")
    ap.add_argument("--robots", default="fr3,lite6,ur5")
    args = ap.parse_args(argv)
    cell = CellService(load_cell(), clock_mode="lockstep")
    cell.start(paused=True)
    try:
        print(
            f"{'robot':6} {'mode':6} {'median ms':>9} {'p90 ms':>7} {'plan ms':>7} {'inserted':>8} "
            f"{'deviation mm':>12} {'on the line mm':>14}"
        )
        for rid in args.robots.split(","):
            svc = cell.robot(rid)
            model = RobotModel(svc.config)
            home_pose = model.pose_list(np.asarray(svc.config.home, dtype=float))
            wps = _line(home_pose)
            times: dict[str, list[float]] = {"joint": [], "linear": []}
            plan_ms: dict[str, list[float]] = {"joint": [], "linear": []}
            last = {}
            for _ in range(args.reps):
                for mode in ("joint", "linear"):
                    svc.ik.clear_cache()
                    t0 = time.perf_counter()
                    r = svc.executor.submit(svc.move_cartesian, wps, "reject", path={"mode": mode}).result()
                    times[mode].append((time.perf_counter() - t0) * 1e3)
                    plan_ms[mode].append(r.plan_ms)
                    last[mode] = r
            for mode in ("joint", "linear"):
                r = last[mode]
                dev, on_line = _deviation(model, r.solution.trajectory, home_pose, wps)
                ins = r.extra.get("path", {}).get("inserted_waypoints", 0)
                print(
                    f"{rid:6} {mode:6} {np.median(times[mode]):9.2f} {np.percentile(times[mode], 90):7.2f} "
                    f"{np.median(plan_ms[mode]):7.2f} {ins:8d} {dev * 1e3:12.4f} {on_line * 1e3:14.4f}"
                )
            print(
                f"{rid:6} ratio linear/joint of the median request time: "
                f"{np.median(times['linear']) / np.median(times['joint']):.1f}"
            )
    finally:
        cell.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
