"""Tracking of the paper's drawing trajectories (18-waypoint 8 cm circle, 0.5 s per waypoint, and a
7-waypoint 0.3 m line) through the dispatchers in lockstep, per driver.

The torque-PID UR5 must stay within 2 mm at the end effector; the position drivers are reported
(and held to the same bound). Errors are FK(measured q) vs FK(q_ref) at every tick.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from support.trajectories import circle_joint_waypoints, drawing_trajectory, line_joint_waypoints

from wosplan.config.schema import PIDGains
from wosplan.kinematics.model import RobotModel
from wosplan.runtime import SimRuntime

EE_BOUND = 0.002  # [m]


def run_drawings(cell, segment: float = 0.5) -> dict[str, dict[str, float]]:
    """Circle, then line, for every robot of ``cell``; returns per robot the max joint [rad] and
    EE [m] errors over both motions and their end states."""
    out: dict[str, dict[str, float]] = {}
    with SimRuntime(cell, clock_mode="lockstep") as rt:
        rt.start(paused=True)
        models = {cfg.id: RobotModel(cfg) for cfg in cell.robots}
        windows: dict[str, list[tuple[float, float]]] = {cfg.id: [] for cfg in cell.robots}
        for shape in ("circle", "line"):
            end = 0.0
            for cfg in cell.robots:
                box = rt.boxes[cfg.id]
                r = box.reserve()
                if shape == "circle":
                    wp = circle_joint_waypoints(models[cfg.id], r.state[0], 0.08, 18)
                else:
                    wp = line_joint_waypoints(models[cfg.id], r.state[0], 0.3, 6)
                traj = drawing_trajectory(r.time, r.state[0], wp, segment)
                assert box.offer(r, traj, f"{cfg.id}-{shape}")
                windows[cfg.id].append((traj.start_time, traj.end_time))
                end = max(end, traj.end_time)
            rt.runner.run_until(end + 0.3)
        for cfg in cell.robots:
            d = rt.dispatchers[cfg.id]
            assert d.fault is None
            tr = d.trace.arrays()
            sel = np.zeros(len(tr["t"]), dtype=bool)
            for a, b in windows[cfg.id]:
                sel |= (tr["t"] >= a) & (tr["t"] <= b)
            m = models[cfg.id]
            q, q_ref = tr["q"][sel], tr["q_ref"][sel]
            ee = max(np.linalg.norm(m.fk_position(a) - m.fk_position(b))
                     for a, b in zip(q, q_ref, strict=True))
            out[cfg.id] = {"joint": float(np.abs(q - q_ref).max()), "ee": float(ee), "kind": cfg.driver.kind}
    return out


@pytest.fixture(scope="module")
def default_results(default_cell):
    return run_drawings(default_cell)


def test_torque_pid_ur5_tracks_the_drawings_within_2mm(default_results, record_property):
    r = default_results["ur5"]
    record_property("ur5_torque", r)
    print("\ntracking (joint rad, EE m):", default_results)
    assert r["kind"] == "torque"
    assert r["ee"] < EE_BOUND
    assert r["ee"] > 0.0  # measured independently of the reference


@pytest.mark.parametrize("robot_id", ["fr3", "lite6"])
def test_position_drivers_track_the_drawings(default_results, robot_id, record_property):
    r = default_results[robot_id]
    record_property(f"{robot_id}_position", r)
    assert r["kind"] == "position"
    assert 0.0 < r["ee"] < EE_BOUND


def test_velocity_driver_tracks_the_drawings(default_cell, cell_of):
    cell = cell_of(default_cell, "lite6")
    lite = cell.robots[0]
    cell = dataclasses.replace(
        cell, robots=(dataclasses.replace(lite, driver=dataclasses.replace(lite.driver, kind="velocity")),)
    )
    r = run_drawings(cell)["lite6"]
    print("\nvelocity driver lite6:", r)
    assert r["kind"] == "velocity" and 0.0 < r["ee"] < EE_BOUND


def test_weak_pid_misses_the_bound(default_cell, cell_of):
    """Control: the 2 mm check can fail -- with gains 1/20 of the config, the UR5 lags visibly."""
    cell = cell_of(default_cell, "ur5")
    ur5 = cell.robots[0]
    g = ur5.driver.gains
    weak = PIDGains(kp=g.kp / 20, kd=g.kd / 20, ki=g.ki)
    ur5 = dataclasses.replace(ur5, driver=dataclasses.replace(ur5.driver, gains=weak))
    r = run_drawings(dataclasses.replace(cell, robots=(ur5,)), segment=0.15)["ur5"]
    assert r["ee"] > EE_BOUND
