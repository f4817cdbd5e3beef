"""CellRuntime (through its alias SimRuntime) + LockstepRunner with the pybullet drivers: lockstep
execution, holds, pacing, determinism, fault isolation, disconnects and thread hygiene."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pybullet as p
import pytest
from support.trajectories import min_jerk, quintic_from_state

from wosplan.config.loader import load_cell
from wosplan.runtime import SimRuntime


@pytest.fixture(scope="module")
def cell():
    full = load_cell(None)
    return dataclasses.replace(full, robots=tuple(r for r in full.robots if r.id in ("lite6", "ur5")))


def offer_move(rt: SimRuntime, robot_id: str, dq: float, duration: float, motion_id: str):
    box = rt.boxes[robot_id]
    r = box.reserve()
    traj = quintic_from_state(r.time, r.state, r.state[0] + dq, duration)
    assert box.offer(r, traj, motion_id)
    return r, traj


def script(cell) -> tuple[dict, list]:
    """A fixed lockstep scenario: a move, a preemption at an odd tick, run to rest."""
    events: list = []
    with SimRuntime(cell, clock_mode="lockstep", on_event=lambda *e: events.append(e[:4])) as rt:
        rt.start(paused=True)
        assert rt.runner.advance(0.05) == pytest.approx(0.05)
        offer_move(rt, "lite6", 0.3, 1.0, "a")
        offer_move(rt, "ur5", -0.2, 1.0, "u")
        assert rt.runner.advance(0.37) == pytest.approx(0.42)
        offer_move(rt, "lite6", -0.1, 0.6, "b")
        rt.runner.run_until(1.6)
        assert rt.clock.now() == pytest.approx(1.6)
        traces = {k: d.trace.arrays() for k, d in rt.dispatchers.items()}
    return traces, events


def test_lockstep_pause_advance_is_deterministic(cell):
    t1, e1 = script(cell)
    t2, e2 = script(cell)
    assert e1 == e2
    kinds = [(rid, k, m) for rid, k, m, _ in e1]
    assert kinds == [
        ("lite6", "started", "a"), ("ur5", "started", "u"), ("lite6", "preempted", "a"),
        ("lite6", "started", "b"), ("lite6", "succeeded", "b"), ("ur5", "succeeded", "u"),
    ]
    for rid in t1:
        for key in t1[rid]:
            np.testing.assert_array_equal(t1[rid][key], t2[rid][key])
        np.testing.assert_allclose(t1[rid]["t"], np.arange(160) * 0.01, atol=1e-12)  # 1.6 not yet ticked


def test_lockstep_trace_equals_the_trajectory_at_tick_times(cell):
    with SimRuntime(cell, clock_mode="lockstep") as rt:
        rt.start(paused=True)
        rt.runner.advance(0.1)
        _, traj = offer_move(rt, "ur5", 0.4, 0.8, "m")
        rt.runner.advance(1.2)
        tr = rt.dispatchers["ur5"].trace.arrays()
    expect = traj.sample(tr["t"])
    for i, key in enumerate(("q_ref", "qd_ref", "qdd_ref")):
        np.testing.assert_allclose(tr[key], expect[:, i], atol=1e-12)
    assert np.abs(tr["q"] - tr["q_ref"]).max() < 2e-3  # and the arm followed


def test_a_reservation_holds_the_lockstep_timeline(cell):
    with SimRuntime(cell, clock_mode="lockstep") as rt:
        rt.start()  # free-running
        box = rt.boxes["lite6"]
        r = box.reserve()
        time.sleep(0.1)
        t_a = rt.clock.now()
        time.sleep(0.3)  # "planning" takes a long time in real time ...
        t_b = rt.clock.now()
        assert t_b == t_a == pytest.approx(r.time)  # ... but the timeline waits at the held tick
        assert box.offer(r, min_jerk(r.time, [r.state[0], r.state[0] + 0.1], [0.5]), "m")
        rt.runner.run_until(r.time + 0.7)
        tr = rt.dispatchers["lite6"].trace.arrays()
    np.testing.assert_allclose(np.diff(tr["t"]), 0.01, atol=1e-12)  # no tick was skipped
    i = int(np.argmin(np.abs(tr["t"] - r.time)))
    np.testing.assert_allclose(tr["q_ref"][i], r.state[0], atol=1e-12)
    np.testing.assert_allclose(tr["q_ref"][-1], r.state[0] + 0.1, atol=1e-12)


def test_a_driver_fault_leaves_the_other_robot_running_and_reset_recovers(cell):
    events: list = []
    with SimRuntime(cell, clock_mode="lockstep", on_event=lambda *e: events.append(e[:3])) as rt:
        rt.start(paused=True)
        offer_move(rt, "lite6", 0.3, 1.0, "l")
        offer_move(rt, "ur5", 0.3, 1.0, "u")
        rt.runner.advance(0.4)
        rt.drivers["lite6"].inject_fault("servo overheated")
        rt.runner.advance(1.0)
        lite, ur5 = rt.dispatchers["lite6"], rt.dispatchers["ur5"]
        assert lite.fault is not None and "servo overheated" in lite.fault
        assert ur5.fault is None
        assert ("lite6", "aborted", "l") in events and ("ur5", "succeeded", "u") in events
        assert lite.ticks == ur5.ticks == 140  # the faulted robot still ticks (records)
        q_fault, _, _ = lite.measured()  # last measurement before the fault
        lite.reset()
        assert lite.fault is None
        q_reset, _, _ = lite.measured()
        np.testing.assert_allclose(q_reset, q_fault, atol=0.02)  # the brakes stopped it nearby
        rt.runner.advance(0.2)
        q_now, _, _ = lite.measured()
        np.testing.assert_allclose(q_now, q_reset, atol=1e-4)  # and it holds there
        np.testing.assert_allclose(lite.reference()[0], q_reset, atol=1e-12)
        offer_move(rt, "lite6", -0.2, 0.5, "again")
        rt.runner.advance(0.8)
        assert ("lite6", "succeeded", "again") in events


def test_simulator_disconnect_faults_the_robots_with_a_driver_error(cell):
    events: list = []
    with SimRuntime(cell, clock_mode="lockstep", on_event=lambda *e: events.append(e)) as rt:
        rt.start(paused=True)
        offer_move(rt, "ur5", 0.3, 1.0, "u")
        rt.runner.advance(0.2)
        with rt.world.lock:
            p.disconnect(physicsClientId=rt.world.client_id)
        rt.runner.advance(0.1)
        for d in rt.dispatchers.values():
            assert d.fault is not None and "pybullet" in d.fault
        aborted = [e for e in events if e[1] == "aborted"]
        assert [(e[0], e[2]) for e in aborted] == [("ur5", "u")]
        assert rt.runner.step_errors > 0


@pytest.mark.parametrize(
    ("mode", "physics"), [("lockstep", None), ("realtime", "thread"), ("realtime", "process")]
)
def test_start_stop_leaks_no_thread(cell, mode, physics):
    # threads are told apart by identity, not name: a daemon another module left running for the
    # session (tests/reliability's rt_server) has threads of the same names
    before = set(threading.enumerate())
    for _ in range(2):
        rt = SimRuntime(cell, clock_mode=mode, physics=physics)
        rt.start()
        try:
            time.sleep(0.15)
            names = sorted(t.name for t in threading.enumerate() if t not in before)
            if mode == "lockstep":
                assert names == ["wosplan-lockstep"]
            elif physics == "thread":
                assert names == ["wosplan-dispatch-lite6", "wosplan-dispatch-ur5", "wosplan-physics"]
            else:  # the physics thread is in the child; here only the link to it and its output's reader
                assert names == [
                    "wosplan-dispatch-lite6",
                    "wosplan-dispatch-ur5",
                    "wosplan-sim-link",
                    "wosplan-sim-output",
                ]
            assert all(d.ticks > 0 for d in rt.dispatchers.values())
        finally:
            rt.stop()  # also when a check failed: its threads would fail every later leak check
        assert set(threading.enumerate()) == before
        if physics == "process":
            assert rt.world is None and not rt.sim.alive  # the child is gone too
        else:
            assert not rt.world.connected
