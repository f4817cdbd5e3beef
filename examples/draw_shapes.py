#!/usr/bin/env python3
"""Offline planning (paper Section IV-B, Fig. 5 and 6): draw a straight line and a circle.

Each robot draws, in a horizontal plane through its resting end-effector position, with the tool
pointing down as it rests:

* a 0.3 m straight line of N = 7 waypoints,
* a circle of radius 8 cm of N = 18 waypoints,

every waypoint 0.5 s after the previous one, each shape ONE ``rt-move-cartesian`` request (the
whole waypoint list), executed by the daemon's 100 Hz dispatcher. The same client code runs on the
FR3, the Lite 6 and the UR5: one interface, many robots.

Afterwards the example reads ``/trace`` (q_ref and measured q per tick), computes the planned
path (FK of q_ref) and the executed path (FK of measured q), and plots them in the drawing plane
with the waypoints, plus one joint's position, velocity and acceleration with the waypoints
marked. It reports the largest deviation of both paths from the ideal line and circle [mm].

Sanity bounds (exit code 1 when one fails): the daemon kept 0.5 s per waypoint; every drawing
succeeded; planned line <= 1 mm on the FR3 (the paper's robot and the issue's bound) and <= 2 mm
on the others (the same 0.3 m line is a larger part of the Lite 6's 0.44 m reach: 1.24 mm there);
planned circle <= 1.5 × the chord sagitta r(1 - cos(π/N))
(1.82 mm for r = 8 cm, N = 18: waypoints lie on the circle, the chords between them fall inside
it by the sagitta, and joint-space interpolation may bend the path by about as much again the
other way); executed paths within 5 mm.

    python examples/draw_shapes.py                       # embedded lockstep daemon, 3 robots
    python examples/draw_shapes.py --url http://127.0.0.1:8080 --robots fr3
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _extras  # noqa: F401  (exits 2 naming the extra to install when matplotlib or httpx is missing)
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from _client import Check, ClientFK, WosplanClient, add_common_args, finish, session

NAME = "draw_shapes"
SEGMENT = 0.5  # [s] per waypoint (the paper's D_i)
LINE_N, LINE_LENGTH = 7, 0.30  # waypoints, [m]
CIRCLE_N, CIRCLE_R = 18, 0.08  # waypoints, [m]
APPROACH = 1.5  # [s] to move to the start of a shape
LINE_PLANNED_MAX_MM = {"fr3": 1.0}  # [mm] per robot; others: LINE_PLANNED_MAX_OTHER_MM
LINE_PLANNED_MAX_OTHER_MM = 2.0
SAGITTA_MM = 1e3 * CIRCLE_R * (1 - math.cos(math.pi / CIRCLE_N))
CIRCLE_PLANNED_MAX_MM = 1.5 * SAGITTA_MM
EXECUTED_MAX_MM = 5.0


@dataclass
class Drawing:
    """One shape drawn by one robot: the request, its answer and what the trace says."""

    shape: str
    waypoints: np.ndarray  # (N, 3) requested positions
    start: np.ndarray  # (3,) where the EE was when the drawing began
    answer: dict[str, Any]
    status: str
    t: np.ndarray  # ticks of the drawing
    q_ref: np.ndarray
    qd_ref: np.ndarray
    qdd_ref: np.ndarray
    q: np.ndarray
    planned: np.ndarray  # (ticks, 3) FK of q_ref
    executed: np.ndarray  # (ticks, 3) FK of q
    planned_dev_mm: float = 0.0
    executed_dev_mm: float = 0.0


def line_deviation(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance [m] of each point of ``P`` from the segment a-b."""
    ab = b - a
    s = np.clip((P - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(P - (a + s[:, None] * ab), axis=1)


def circle_deviation(P: np.ndarray, center: np.ndarray, r: float) -> np.ndarray:
    """Distance [m] of each point of ``P`` from the horizontal circle (center, r)."""
    d = P - center
    return np.hypot(np.hypot(d[:, 0], d[:, 1]) - r, d[:, 2])


def move_and_wait(client: WosplanClient, robot: str, waypoints: list[tuple[list[float], float]],
                  on_infeasible: str = "reject") -> tuple[dict[str, Any], str]:
    """Send one ``rt-move-cartesian`` and wait (advance or sleep) until it is done; answer, status."""
    ans = client.move_cartesian(robot, waypoints, on_infeasible)
    return ans, client.finish_motion(robot, ans, settle=0.3)


def draw(client: WosplanClient, fk: ClientFK, robot: str, shape: str, targets: np.ndarray,
         rpy: list[float]) -> Drawing:
    """Draw ``targets`` from where the EE rests now (the caller moved it to the shape's start): ONE
    request of 0.5 s waypoints; wait for it, then collect the trace rows of its execution."""
    start = np.asarray(client.state(robot)["pose"][:3])
    ans, status = move_and_wait(client, robot, [([*p, *rpy], SEGMENT) for p in targets.tolist()])
    tr = client.trace(robot, last=ans["duration"] + 2.0)
    sel = (tr["t"] >= ans["start_time"] - 1e-9) & (tr["t"] <= ans["start_time"] + ans["duration"] + 1e-9)
    rows = {k: v[sel] for k, v in tr.items()}
    return Drawing(
        shape, targets, start, ans, status, rows["t"], rows["q_ref"], rows["qd_ref"], rows["qdd_ref"],
        rows["q"], fk.positions(rows["q_ref"]), fk.positions(rows["q"]),
    )


def run_robot(client: WosplanClient, robot: str) -> tuple[Drawing, Drawing]:
    """Line then circle on ``robot``, in the horizontal plane through its resting EE position."""
    fk = ClientFK(robot)  # client-side FK, for the plots and deviations only
    pose0 = client.state(robot)["pose"]
    c = np.asarray(pose0[:3])
    rpy = list(pose0[3:])
    # line along y, centred on the resting position
    half = np.array([0.0, LINE_LENGTH / 2, 0.0])
    a, b = c - half, c + half
    move_and_wait(client, robot, [([*a, *rpy], APPROACH)], "stretch")
    line_wps = np.array([a + (b - a) * (i / LINE_N) for i in range(1, LINE_N + 1)])
    line = draw(client, fk, robot, "line", line_wps, rpy)
    line.planned_dev_mm = 1e3 * float(line_deviation(line.planned, a, b).max())
    line.executed_dev_mm = 1e3 * float(line_deviation(line.executed, a, b).max())
    # circle around the resting position, starting and ending at angle 0
    start = c + np.array([CIRCLE_R, 0.0, 0.0])
    move_and_wait(client, robot, [([*start, *rpy], APPROACH)], "stretch")
    ang = 2 * math.pi * np.arange(1, CIRCLE_N + 1) / CIRCLE_N
    circle_wps = c + CIRCLE_R * np.stack([np.cos(ang), np.sin(ang), 0 * ang], axis=1)
    circle = draw(client, fk, robot, "circle", circle_wps, rpy)
    circle.planned_dev_mm = 1e3 * float(circle_deviation(circle.planned, c, CIRCLE_R).max())
    circle.executed_dev_mm = 1e3 * float(circle_deviation(circle.executed, c, CIRCLE_R).max())
    move_and_wait(client, robot, [(pose0, APPROACH)], "stretch")  # back to rest
    return line, circle


# -- figures ---------------------------------------------------------------------------------------
def plot_paths(robot: str, drawings: tuple[Drawing, Drawing], path: Path) -> None:
    """Fig. 5 style: waypoints, planned and executed path in the drawing (x-y) plane."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.2))
    for ax, d in zip(axes, drawings, strict=True):
        if d.shape == "circle":
            c = d.waypoints.mean(axis=0)
            a = np.linspace(0, 2 * math.pi, 400)
            ax.plot(c[0] + CIRCLE_R * np.cos(a), c[1] + CIRCLE_R * np.sin(a), color="0.8", lw=3,
                    label="ideal circle")
        else:
            ax.plot([d.start[0], d.waypoints[-1, 0]], [d.start[1], d.waypoints[-1, 1]], color="0.8", lw=3,
                    label="ideal line")
        ax.plot(d.planned[:, 0], d.planned[:, 1], "g-", lw=1.5, label="planned (FK of q_ref)")
        ax.plot(d.executed[:, 0], d.executed[:, 1], "r--", lw=1.2, label="executed (FK of measured q)")
        ax.plot(d.waypoints[:, 0], d.waypoints[:, 1], "bo", ms=4, label=f"waypoints (N = {len(d.waypoints)})")
        ax.set_title(f"{robot} {d.shape}: max dev. planned {d.planned_dev_mm:.2f} mm, "
                     f"executed {d.executed_dev_mm:.2f} mm", fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_joint(robot: str, drawings: tuple[Drawing, Drawing], path: Path) -> None:
    """Fig. 6 style: one joint's q, qd, qdd (planned; measured q and its finite-difference rate)
    against time, with the waypoints (d_i, T_i) marked. The joint is the one the circle moves most."""
    j = int(np.argmax(np.ptp(drawings[1].q_ref, axis=0)))
    fig, axes = plt.subplots(3, 2, figsize=(9, 6), sharex="col")
    for col, d in enumerate(drawings):
        T = d.answer["start_time"] + SEGMENT * np.arange(1, len(d.waypoints) + 1)
        D = np.array([w[j] for w in d.answer["joint_waypoints"]])
        qd_meas = np.gradient(d.q[:, j], d.t)
        ax = axes[0, col]
        ax.plot(d.t, d.q_ref[:, j], "g-", label="planned")
        ax.plot(d.t, d.q[:, j], "r--", label="measured")
        ax.plot(T, D, "bo", ms=4, label="waypoints (d_i, T_i)")
        ax.set_ylabel("q [rad]")
        ax.set_title(f"{robot} joint {j + 1}, {d.shape}", fontsize=9)
        ax.legend(fontsize=7)
        axes[1, col].plot(d.t, d.qd_ref[:, j], "g-")
        axes[1, col].plot(d.t, qd_meas, "r--", lw=0.8)
        axes[1, col].set_ylabel("qd [rad/s]")
        axes[2, col].plot(d.t, d.qdd_ref[:, j], "g-")
        axes[2, col].set_ylabel("qdd [rad/s²]")
        axes[2, col].set_xlabel("robot-clock time [s]")
        for ax in axes[:, col]:
            for t in T:
                ax.axvline(t, color="b", lw=0.4, alpha=0.4)
            ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# -- main --------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="draw_shapes.py", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(parser, NAME)
    parser.add_argument("--robots", default=None,
                        help="comma-separated robot ids (default: fr3,lite6,ur5; with --quick: fr3)")
    args = parser.parse_args(argv)
    robots = (args.robots or ("fr3" if args.quick else "fr3,lite6,ur5")).split(",")
    args.out.mkdir(parents=True, exist_ok=True)

    results: dict[str, Any] = {"example": NAME, "segment_s": SEGMENT, "sagitta_mm": round(SAGITTA_MM, 3)}
    checks: list[Check] = []
    figures: list[str] = []  # this run's (the folder may hold an earlier run's too)
    with session(args) as s:
        served = {r["id"]: r for r in s.client.robots()}
        print(f"daemon {s.client.url} ({'lockstep' if s.client.lockstep else 'real time'}), "
              f"robots {', '.join(served)}")
        for robot in robots:
            if robot not in served:
                checks.append(Check(f"{robot} served", False, f"the daemon serves {sorted(served)}"))
                continue
            line, circle = run_robot(s.client, robot)
            for name, plot in ((f"{robot}_paths.png", plot_paths), (f"{robot}_joint.png", plot_joint)):
                plot(robot, (line, circle), args.out / name)
                figures.append(name)
            line_bound = LINE_PLANNED_MAX_MM.get(robot, LINE_PLANNED_MAX_OTHER_MM)
            for d, bound in ((line, line_bound), (circle, CIRCLE_PLANNED_MAX_MM)):
                key = f"{robot}_{d.shape}"
                results[f"{key}_planned_dev_mm"] = round(d.planned_dev_mm, 3)
                results[f"{key}_executed_dev_mm"] = round(d.executed_dev_mm, 3)
                n = len(d.waypoints)
                checks += [
                    Check(f"{key} succeeded", d.status == "succeeded", f"status {d.status}"),
                    Check(f"{key} kept {SEGMENT} s per waypoint",
                          abs(d.answer["duration"] - n * SEGMENT) < 1e-9,
                          f"duration {d.answer['duration']} s for {n} waypoints"),
                    Check(f"{key} planned deviation", d.planned_dev_mm <= bound,
                          f"{d.planned_dev_mm:.3f} mm <= {bound:.3f} mm"),
                    Check(f"{key} executed deviation", d.executed_dev_mm <= EXECUTED_MAX_MM,
                          f"{d.executed_dev_mm:.3f} mm <= {EXECUTED_MAX_MM} mm"),
                ]
            print(f"{robot}: line planned {line.planned_dev_mm:.3f} mm, "
                  f"executed {line.executed_dev_mm:.3f} mm; circle planned {circle.planned_dev_mm:.3f} mm, "
                  f"executed {circle.executed_dev_mm:.3f} mm")
    results["figures"] = sorted(figures)
    return finish(results, checks, args.json)


if __name__ == "__main__":
    sys.exit(main())
