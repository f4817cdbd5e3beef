"""Limits between the ticks, and the figures document.

The planner enforces the limits at the control-rate grid; a realtime dispatcher evaluates the
reference at the time each tick actually runs (up to a period late), so what is sent between grid
points must be within the limits too. The reliability suite found the planner enforcing them only
at the grid (50 Hz teleop plans reached 1.05-1.3 × a_max between ticks); these deterministic,
planner-level tests pin the fix (convex-hull rows between the ticks, QPStructure._hull_pieces).
"""

from __future__ import annotations

import functools
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from wosplan.bench.soak import BEGIN, END, joint_path
from wosplan.config import load_cell
from wosplan.planning.planner import Planner

DOC = Path(__file__).resolve().parents[2] / "docs" / "reliability.md"
# found by test_rel_fuzz (hypothesis): a first waypoint 7 ms (less than a tick) after the start
SUB_TICK = (
    [0.4, -1.3247587048545462, 1.6956829395375004, -1.57, -1.581624235160136, -0.10596953948881427],
    [
        -0.014352369687740285,
        -1.57,
        1.8575974129684671,
        -1.9167607414598833,
        -1.7376152799836828,
        0.3165267394461714,
    ],
)
SUB_TICK_D = (0.006995640131254044, 2.363900951675838)


def _dense(traj, t0: float, t1: float, n: int = 2001) -> np.ndarray:
    return traj.sample(np.linspace(t0, t1, n))


def test_teleop_plans_stay_within_the_velocity_and_acceleration_limits_between_ticks():
    cfg = load_cell().robot("lite6")
    lim = cfg.limits
    planner = Planner(lim, degree=cfg.degree, control_hz=cfg.control_hz)
    path = joint_path(cfg.home, lim.q_min, lim.q_max, 0.2, 0.5)
    state = np.zeros((3, cfg.dof))
    state[0] = cfg.home
    worst_v = worst_a = 0.0
    t = 0.0
    for k in range(100):  # 2 s of the load test's stream, each request preempting the last
        W = np.array([path(k * 0.02 + 0.02 * (i + 1)) for i in range(5)])
        traj = planner.plan(state, W, np.full(5, 0.02), start_time=t, policy="tail").trajectory
        d = _dense(traj, t, traj.end_time)
        worst_v = max(worst_v, float(np.max(np.abs(d[:, 1]) / lim.v_max)))
        worst_a = max(worst_a, float(np.max(np.abs(d[:, 2]) / lim.a_max)))
        t += 0.02
        state = traj.state_at(t)[:3]
    assert worst_a <= 1 + 1e-6, f"max |qdd| between ticks = {worst_a:.3f} × a_max"
    assert worst_v <= 1 + 1e-6, f"max |qd| between ticks = {worst_v:.3f} × v_max"
    assert worst_a > 0.5, "the stream never came near the acceleration limit: the test proves nothing"


@functools.cache
def _sub_tick_plan():
    cfg = load_cell().robot("ur5")
    planner = Planner(cfg.limits, degree=cfg.degree, control_hz=cfg.control_hz)
    state = np.zeros((3, cfg.dof))
    state[0] = cfg.home
    t = time.perf_counter()
    try:
        sol = planner.plan(state, np.array(SUB_TICK), np.array(SUB_TICK_D), start_time=0.0, policy="reject")
    except Exception as exc:  # a rejection is a correct answer
        return None, exc, time.perf_counter() - t, cfg.limits
    return sol, None, time.perf_counter() - t, cfg.limits


def test_a_sub_tick_waypoint_is_rejected_or_planned_within_the_limits():
    sol, _exc, _dt, lim = _sub_tick_plan()
    if sol is None:
        return
    d = _dense(sol.trajectory, 0.0, 0.02)
    assert np.max(np.abs(d[:, 1]) / lim.v_max) <= 1 + 1e-6
    assert np.max(np.abs(d[:, 2]) / lim.a_max) <= 1 + 1e-6


def test_a_pathological_request_is_answered_quickly():
    _sol, _exc, dt, _lim = _sub_tick_plan()
    assert dt < 0.5, f"planning took {dt:.2f} s"


def test_the_figures_section_is_produced_by_the_soak_command():
    text = DOC.read_text()
    i, j = text.find(BEGIN), text.find(END)
    assert 0 <= i < j, "docs/reliability.md has no figures section"
    section = text[i:j]
    assert re.search(r"Produced by `python -m wosplan\.bench\.soak [^`]*`", section)
    for field in (
        "teleop sent",
        "missed",
        "lateness",
        "max v / a / j ratio",
        "State subscriber",
        "HTTP poller",
        "WebSocket abuse",
        "RSS",
    ):
        assert field in section, field
    for robot in ("fr3", "lite6", "ur5"):
        assert re.search(rf"^\| {robot} \| \d+ \| \d+ \|", section, re.MULTILINE), robot


def test_a_sub_microsecond_duration_is_answered_without_huge_allocations():
    code = textwrap.dedent("""
        import resource, numpy as np
        resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, 3 * 2**30))  # a MemoryError, not the OOM killer
        from wosplan.config import load_cell
        from wosplan.errors import WosplanError
        from wosplan.planning.planner import Planner
        cfg = load_cell().robot("fr3")
        planner = Planner(cfg.limits, degree=cfg.degree, control_hz=cfg.control_hz)
        state = np.zeros((3, 7)); state[0] = cfg.home
        try:
            planner.plan(state, np.array([cfg.home + 0.1, cfg.home + 0.3]), np.array([1e-9, 3.0]),
                         start_time=0.0, policy="tail")
        except WosplanError as exc:
            print("rejected", exc.code)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-400:]
