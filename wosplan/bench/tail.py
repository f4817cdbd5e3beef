"""``wosplan bench tail``: how much later a stopped stream comes to rest, as a function of speed.

Issue 10: "When a stream stops, the arm comes to rest at the last pose within its limits, later by
the lengthened tail. Measure and document how much later, as a function of speed."

Scenario (the planner alone, no server): FR3 (its limits, degree, 100 Hz control grid); every
joint moving at speed v [rad/s] from the state (q_home, v, 0); the streaming buffer of 5 waypoints
0.04 s apart on that ramp (d_i = q_home + v * i * D), the last of which must be reached at rest.
For each v the planner is asked with ``on_infeasible = tail`` (and, as a baseline in the same run,
``reject`` and ``stretch``). Reported per v:

* ``tail_extension`` [s]: how much the last segment was lengthened, i.e. how much later than the
  requested last-waypoint time the arm comes to rest (the extra delay when the stream stops);
* ``applied``: the policy actually applied (``none``, ``tail``, or ``stretch`` as the fallback);
* ``estimate`` [s]: the closed form ``max(0, 3 v / a_max - D)`` (a stop within one segment of
  length T from speed v needs a peak acceleration of about 3 v / T; docs/design/planner.md);
* ``stretch_delay`` [s]: for comparison, how much later the arm would rest under ``stretch``
  (all five durations scaled), and whether ``reject`` refused the request;
* ``peak_acc`` [rad/s^2]: the largest |qdd| of the tail plan (sampled at 1 kHz), within a_max.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from wosplan.bench._common import robot_config
from wosplan.errors import WosplanError

__all__ = ["SPEEDS", "add_parser", "format_text", "run", "run_cli"]

#: Joint speeds [rad/s] of the table.
SPEEDS: tuple[float, ...] = (0.1, 0.25, 0.5, 1.0, 1.5, 2.0)
#: Buffer length and spacing [s] of the streaming scenario (the paper's teleop buffer).
N_WAYPOINTS, SPACING = 5, 0.04


def run(speeds: tuple[float, ...] = SPEEDS, robot_id: str = "fr3", repeats: int = 5) -> dict[str, Any]:
    """Plan the ramp buffer at every speed; ``{"scenario", "rows": [...]}`` (JSON-ready).

    ``repeats`` tail solves per speed are timed (``plan_ms`` is their median).
    """
    from wosplan.planning.planner import Planner

    robot = robot_config(robot_id)
    lim = robot.limits
    planner = Planner(lim, degree=robot.degree, control_hz=robot.control_hz)
    dof = robot.dof
    D = np.full(N_WAYPOINTS, SPACING)
    a_min = float(np.min(lim.a_max))
    rows = []
    for v in speeds:
        if v > float(np.min(lim.v_max)):
            raise WosplanError(f"speed {v} rad/s is above the robot's smallest v_max")
        init = np.zeros((3, dof))
        init[0] = robot.home
        init[1] = v
        W = np.array([robot.home + v * SPACING * (i + 1) for i in range(N_WAYPOINTS)])
        times = []
        sol = None
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            sol = planner.solve(init, W, D, policy="tail")
            times.append((time.perf_counter() - t0) * 1e3)
        assert sol is not None
        if not sol.found or sol.trajectory is None:
            raise WosplanError(f"tail found no plan at v = {v}: {sol.error}")
        rej = planner.solve(init, W, D, policy="reject")
        stretch = planner.solve(init, W, D, policy="stretch")
        total = float(np.sum(sol.durations))
        ts = np.linspace(0.0, total, max(2, int(total * 1000) + 1))
        qdd = np.array([sol.trajectory.state_at(t)[2] for t in ts])
        stretch_delay = float(np.sum(stretch.durations) - np.sum(D)) if stretch.found else float("nan")
        rows.append(
            {
                "v": float(v),
                "applied": sol.applied,
                "tail_extension_s": float(sol.tail_extension),
                "rest_delay_s": total - float(np.sum(D)),
                "estimate_s": max(0.0, 3.0 * v / a_min - SPACING),
                "scale": float(sol.scale),
                "reject_refused": not rej.found,
                "reject_limit": (rej.error.details.get("limit") if rej.error is not None else None),
                "stretch_delay_s": stretch_delay,
                "peak_acc": float(np.abs(qdd).max()),
                "a_max": a_min,
                "plan_ms": float(np.median(times)),
            }
        )
    return {
        "scenario": {
            "robot": robot.id,
            "dof": dof,
            "degree": robot.degree,
            "control_hz": robot.control_hz,
            "waypoints": N_WAYPOINTS,
            "spacing_s": SPACING,
            "start_state": "(q_home, v on every joint, 0)",
            "estimate": "max(0, 3 v / a_max - D)",
        },
        "rows": rows,
    }


def format_text(r: dict[str, Any]) -> str:
    """The tail-vs-speed table as text."""
    sc = r["scenario"]
    lines = [
        f"tail extension vs speed: {sc['robot']} ({sc['dof']} joints, degree {sc['degree']}, "
        f"{sc['control_hz']:g} Hz), {sc['waypoints']} waypoints x {sc['spacing_s']} s on a ramp at v, "
        "policy tail",
        f"{'v rad/s':>8s} {'applied':>8s} {'tail s':>8s} {'rest +s':>8s} {'3v/a-D':>8s} "
        f"{'stretch+s':>9s} {'reject':>20s} {'|qdd|max':>9s} {'plan ms':>8s}",
    ]
    for x in r["rows"]:
        rej = f"refused:{x['reject_limit']}" if x["reject_refused"] else "ok"
        lines.append(
            f"{x['v']:8.2f} {x['applied']:>8s} {x['tail_extension_s']:8.3f} {x['rest_delay_s']:8.3f} "
            f"{x['estimate_s']:8.3f} {x['stretch_delay_s']:9.3f} {rej:>20s} {x['peak_acc']:9.2f} "
            f"{x['plan_ms']:8.2f}"
        )
    lines.append(
        "tail s: lengthening of the last segment = how much later the arm rests than the last "
        "waypoint's requested time; stretch+s: the same under `stretch` (all durations scaled)"
    )
    return "\n".join(lines)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Register ``tail`` on a bench sub-parser set."""
    p = sub.add_parser(
        "tail",
        help="stop delay of a streamed buffer (tail extension) vs joint speed",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--robot", default="fr3", help="robot id of the default cell (default fr3)")
    p.add_argument(
        "--speeds",
        type=float,
        nargs="+",
        default=list(SPEEDS),
        help="joint speeds [rad/s] (default 0.1 0.25 0.5 1 1.5 2)",
    )
    p.add_argument("--repeats", type=int, default=5, help="timed tail solves per speed (default 5)")
    p.add_argument("--json", action="store_true", help="print one JSON object with every figure")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of ``wosplan bench tail``; returns the exit code."""
    try:
        r = run(tuple(args.speeds), args.robot, args.repeats)
    except WosplanError as exc:
        print(f"wosplan bench tail: {exc.message}", file=sys.stderr)
        return 2
    print(json.dumps(r, indent=2) if args.json else format_text(r))
    return 0
