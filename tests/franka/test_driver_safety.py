"""The libfranka driver's safety nets: the stop after a stall keeps every limit, a loop that falls
too far behind faults instead of dropping references, a hung hand times out, and a real arm's
start pose is read at start; a failed hand command leaves what is known of the hand, and a hand
whose server restarted reconnects before it sends a command.

The stop is checked directly on :func:`plan_stop` (deterministic); the rest runs against franka-sim
(a hung hand is a SIGSTOPped franka-sim).
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import closing
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from franka_util import ROBOT_FILE, write_cell

from wosplan.config.loader import load_cell, load_robot
from wosplan.drivers.libfranka.driver import CYCLE, LibfrankaDriver, plan_stop
from wosplan.drivers.libfranka.family import import_pylibfranka
from wosplan.drivers.libfranka.hand import FrankaHand
from wosplan.drivers.libfranka.simulator import FrankaSim, free_loopback_host
from wosplan.errors import DriverError
from wosplan.planning.limits import JointLimits
from wosplan.runtime.cell import CellRuntime

LIM = load_robot(ROBOT_FILE).limits
FR3_JERK = 5000.0  # [rad/s³] libfranka's kMaxJointJerk (FR3): the acceleration-discontinuity reflex
# the reviewer's case needs braking at 15 rad/s² to be within the limits
LIM15 = JointLimits(LIM.q_min, LIM.q_max, LIM.v_max, np.full(7, 15.0), LIM.j_max)


def _states() -> list[tuple[str, JointLimits, np.ndarray, np.ndarray, np.ndarray]]:
    mid = 0.5 * (LIM.q_min + LIM.q_max)
    out = []
    # 1 rad/s braking at 15 rad/s² with q_max 0.04 rad ahead: the plan stops within 0.033 rad
    q = mid.copy()
    q[0] = LIM.q_max[0] - 0.04
    v, a = np.zeros(7), np.zeros(7)
    v[0], a[0] = 1.0, -15.0
    out.append(("braking toward q_max", LIM15, q, v, a))
    # every joint at once: cruising, accelerating, braking toward q_min, at rest, slow
    q = mid.copy()
    q[2] = LIM.q_min[2] + 0.2
    v = np.array([1.3, -1.0, -1.5, 0.0, 2.0, -0.5, 1e-4])
    a = np.array([0.0, -4.0, 9.0, 0.0, 3.0, 2.0, 0.0])
    out.append(("mixed", LIM, q, v, a))
    out.append(("at rest", LIM, mid.copy(), np.zeros(7), np.zeros(7)))
    q = LIM.q_min + 0.3
    out.append(("accelerating toward q_min", LIM, q, -np.full(7, 0.8), -np.full(7, 4.0)))
    return out


@pytest.mark.parametrize(("name", "lim", "q", "v", "a"), _states(), ids=[s[0] for s in _states()])
def test_stop_after_a_stall_keeps_every_limit(
    name: str, lim: JointLimits, q: np.ndarray, v: np.ndarray, a: np.ndarray
) -> None:
    stop = plan_stop(q, v, a, lim)
    assert stop.within_limits and stop.worst <= 1.0, (name, stop.worst)
    p0, v0, a0 = stop.sample(0.0)
    np.testing.assert_allclose(np.vstack([p0, v0, a0]), np.vstack([q, v, a]), atol=1e-9)
    # densely, and as libfranka sees it: the 1 kHz commands' finite differences
    t = np.arange(0.0, stop.duration + 2 * CYCLE, 1e-4)
    P, V, A = (np.array(x) for x in zip(*(stop.sample(s) for s in t), strict=True))
    assert np.all(lim.q_min - 1e-12 <= P) and np.all(lim.q_max + 1e-12 >= P), name
    assert np.all(np.abs(V) <= lim.v_max * (1 + 1e-9)), np.abs(V).max(0)
    assert np.all(np.abs(A) <= lim.a_max * (1 + 1e-9)), np.abs(A).max(0)
    J = np.diff(A, axis=0) / 1e-4
    assert np.all(np.abs(J) <= lim.j_max * (1 + 1e-6)), np.abs(J).max(0)
    Q = P[:: round(CYCLE / 1e-4)]
    dq = np.diff(Q, axis=0) / CYCLE
    assert np.all(np.abs(dq) <= lim.v_max), np.abs(dq).max(0)
    assert np.all(np.abs(np.diff(dq, axis=0)) / CYCLE <= lim.a_max * 1.01), name
    # the junction: the coast before it (constant acceleration) then the stop, at 1 kHz, and with
    # the robot bridging lost cycles at the start at frozen acceleration, against libfranka's limits
    steps = np.arange(1, round(stop.duration / CYCLE) + 3) * CYCLE
    for lost in (0, 1, 2):
        Q = [q - v * k * CYCLE + 0.5 * a * (k * CYCLE) ** 2 for k in (3, 2, 1, 0)]
        Q += [stop.sample(s)[0] for s in steps]
        Q = np.array(Q)
        for g in range(4, 4 + lost):
            Q[g] = Q[g - 1] + (Q[g - 1] - Q[g - 2]) + (Q[g - 1] - 2 * Q[g - 2] + Q[g - 3])
        dq = np.diff(Q, axis=0) / CYCLE
        ddq = np.diff(dq, axis=0) / CYCLE
        dddq = np.diff(ddq, axis=0) / CYCLE
        assert np.all(np.abs(dq) <= lim.v_max * 1.01), (name, lost, np.abs(dq).max(0))
        assert np.all(np.abs(ddq) <= lim.a_max * 1.01), (name, lost, np.abs(ddq).max(0))
        assert np.all(np.abs(dddq) <= FR3_JERK), (name, lost, np.abs(dddq).max(0))
    # and it comes to rest, going on the way it went (no reversal)
    pe, ve, ae = stop.sample(stop.duration)
    assert np.allclose(ve, 0.0, atol=1e-9) and np.allclose(ae, 0.0, atol=1e-6)
    moving = np.abs(v) > 1e-3
    assert np.all(np.sign(pe - q)[moving] == np.sign(v)[moving])
    if name == "braking toward q_max":
        assert pe[0] - q[0] <= 0.04 + 1e-12  # the former stop travelled 0.100 rad here


def test_stop_with_no_stop_within_limits_still_keeps_the_position() -> None:
    # 1 rad/s braking at the 15 rad/s² limit, q_max 0.0345 rad ahead: a quintic needs ~0.036 rad
    q = 0.5 * (LIM.q_min + LIM.q_max)
    q[0] = LIM.q_max[0] - 0.0345
    v, a = np.zeros(7), np.zeros(7)
    v[0], a[0] = 1.0, -15.0
    stop = plan_stop(q, v, a, LIM15)
    assert not stop.within_limits and stop.worst > 1.0
    t = np.arange(0.0, stop.duration, 1e-4)
    P = np.array([stop.sample(s)[0] for s in t])
    assert np.all(LIM.q_max + 1e-12 >= P)  # the position reflex is the one not to trip


class _Clock:
    """The daemon's clock with an offset: moving it on is a loop that fell behind."""

    def __init__(self) -> None:
        self.offset = 0.0

    def now(self) -> float:
        return time.monotonic() + self.offset


@pytest.fixture(scope="module")
def pf():
    return import_pylibfranka()


def test_a_loop_too_far_behind_faults_instead_of_dropping_references(sim: FrankaSim, pf) -> None:
    cfg = load_robot(ROBOT_FILE)
    clock = _Clock()
    drv = LibfrankaDriver("franka", 7, sim.host, "ignore", clock, 100.0, cfg.limits, pf, max_lag=2.0)
    try:
        drv.start()
        while drv.cycles < 20:
            time.sleep(0.01)
        q = drv.read()[0]
        z = np.zeros(7)
        # franka-sim may itself run a few hundred ms behind real time on a loaded machine, so the
        # bound is far above that and the accepted write only a little behind
        clock.offset = 0.1  # behind, within the bound: queued, nothing dropped
        drv.tick_time = clock.now()
        drv.write(q, z, z)
        assert drv.fault is None
        clock.offset = 5.0
        drv.tick_time = clock.now()
        with pytest.raises(DriverError) as err:
            drv.write(q, z, z)
        assert err.value.details["lag"] > 2.0 and err.value.details["max_lag"] == 2.0
        assert "behind the dispatcher" in drv.fault
        assert drv.metrics()["queued"] == 0
        with pytest.raises(DriverError):  # stays faulted until reset
            drv.write(q, z, z)
    finally:
        drv.close()


def test_a_stalled_dispatcher_mid_motion_brings_the_arm_to_rest(sim: FrankaSim, pf) -> None:
    cfg = load_robot(ROBOT_FILE)
    drv = LibfrankaDriver("franka", 7, sim.host, "ignore", _Clock(), 100.0, cfg.limits, pf, max_lag=30.0)
    try:
        drv.start()
        while drv.cycles < 20:
            time.sleep(0.01)
        q0 = drv.read()[0]
        # joint 1 on a 0.3 rad minimum-jerk move over 1 s; the references stop at its peak speed
        t0 = drv.clock.now() + 0.02
        for k in range(51):
            x = k / 100
            q, v, a = q0.copy(), np.zeros(7), np.zeros(7)
            q[0] += 0.3 * (10 * x**3 - 15 * x**4 + 6 * x**5)
            v[0] = 0.3 * (30 * x**2 - 60 * x**3 + 30 * x**4)
            a[0] = 0.3 * (60 * x - 180 * x**2 + 120 * x**3)
            drv.tick_time = t0 + k / 100  # on time: the references' times match their values
            time.sleep(max(drv.tick_time - drv.clock.now(), 0.0))
            drv.write(q, v, a)
        while drv.stops == 0:
            assert drv.fault is None, drv.fault
            time.sleep(0.002)
        time.sleep(0.03)  # a loaded machine: the stalled stream's next reference comes mid-stop
        x = 0.51
        q[0] = q0[0] + 0.3 * (10 * x**3 - 15 * x**4 + 6 * x**5)
        v[0] = 0.3 * (30 * x**2 - 60 * x**3 + 30 * x**4)
        a[0] = 0.3 * (60 * x - 180 * x**2 + 120 * x**3)
        drv.tick_time = t0 + 0.51
        drv.write(q, v, a)
        while np.abs(drv.read()[1]).max() > 1e-3:
            assert drv.fault is None, drv.fault
            time.sleep(0.05)
        assert drv.fault is None and drv.stops == 1 and drv.metrics()["dropped_in_stop"] == 1
        assert drv.read()[0][0] < q0[0] + 0.3  # stopped short of where the move went
    finally:
        drv.close()


def test_start_reads_the_pose_the_arm_stands_at(sim: FrankaSim, pf, tmp_path: Path) -> None:
    rt = CellRuntime(load_cell(write_cell(tmp_path, sim.host)), clock_mode="realtime")
    try:
        drv = rt.drivers["franka"]
        built = drv.read()[0]
        # move joint 1 by 0.1 rad through the idle connection ("by hand", before start)
        ctl = drv._robot.start_joint_position_control(pf.ControllerMode.JointImpedance)
        state, _ = ctl.readOnce()
        q0, t = np.array(state.q), 0.0
        while True:
            state, d = ctl.readOnce()
            t += d.to_sec()
            x = min(t, 1.0)
            q = q0.copy()
            q[0] += 0.1 * (10 * x**3 - 15 * x**4 + 6 * x**5)
            cmd = pf.JointPositions(q.tolist())
            cmd.motion_finished = t >= 1.05
            ctl.writeOnce(cmd)
            if cmd.motion_finished:
                break
        del ctl
        rt.start()
        ref = rt.dispatchers["franka"].reference()[0]
        assert abs(ref[0] - built[0] - 0.1) < 0.01, (ref[0], built[0])
        assert abs(rt.boxes["franka"].active[0].state_at(0.0)[0][0] - ref[0]) < 1e-9
    finally:
        rt.stop()


def test_a_hung_hand_times_out_and_close_does_not_wait(sim: FrankaSim, pf) -> None:
    cfg = load_robot(ROBOT_FILE)
    hand = FrankaHand(cfg, sim.host, pf)
    assert hand.command("open")["action"] == "open"
    os.kill(sim.pid, signal.SIGSTOP)  # the hand stops answering
    try:
        with pytest.raises(DriverError) as err:
            hand.command("close", 0.02, timeout=0.5)
        assert err.value.details["timeout"] == 0.5 and "did not finish" in str(err.value)
        box: dict[str, BaseException] = {}

        def wait() -> None:
            try:
                hand.command("close", 0.02, timeout=600.0)
            except DriverError as exc:
                box["err"] = exc

        th = threading.Thread(target=wait, daemon=True)
        th.start()
        while not hand.state()["moving"]:
            time.sleep(0.01)
        hand.close()
        th.join(60.0)
        assert not th.is_alive() and "shut down" in str(box["err"])
    finally:
        os.kill(sim.pid, signal.SIGCONT)
    with closing(FrankaHand(cfg, sim.host, pf)) as hand2:  # the hand answers again
        assert hand2.command("open")["action"] == "open"


def _hand_connects(sim: FrankaSim) -> int:
    """How many times a hand connected to ``sim`` (franka-sim logs each)."""
    return sim.log.read_text(errors="replace").count("Gripper Connect from")


@pytest.fixture
def holding(franka_sim_python: Path, franka_mjcf: Path, tmp_path: Path) -> Iterator[FrankaSim]:
    """A franka-sim of its own whose hand has a 30 mm object between its fingers."""
    with FrankaSim(
        franka_sim_python, franka_mjcf, free_loopback_host(), log=tmp_path / "sim.log", object_width=0.03
    ) as s:
        yield s


def test_a_command_the_hand_refused_leaves_the_hand_s_own_state(holding: FrankaSim, pf) -> None:
    cfg = load_robot(ROBOT_FILE)
    # a stroke past the hand's 0.08 m: an open to 0.09 m passes validation and the hand refuses it
    wide = replace(cfg, gripper=replace(cfg.gripper, finger_max=0.05))
    with closing(FrankaHand(wide, holding.host, pf)) as hand:
        closed = hand.command("close")
        assert closed["grasped"] is True and abs(closed["width"] - 0.03) < 1e-6, closed
        with pytest.raises(DriverError, match="libfranka"):
            hand.command("open", 0.09)
        # the fingers never moved: the hand, re-read, still holds the object
        assert hand.state() == {"width": closed["width"], "grasped": True, "moving": False}


def test_a_hand_that_connects_to_fingers_holding_an_object_says_so(holding: FrankaSim, pf) -> None:
    """A daemon restarted while the hand holds an object reports it held from its first state."""
    cfg = load_robot(ROBOT_FILE)
    with closing(FrankaHand(cfg, holding.host, pf)) as first:
        closed = first.command("close")
        assert closed["grasped"] is True, closed
    with closing(FrankaHand(cfg, holding.host, pf)) as again:
        assert again.state() == {"width": closed["width"], "grasped": True, "moving": False}
        assert again.command("open")["grasped"] is False


def test_a_close_the_hand_did_not_answer_holds_nothing_known(holding: FrankaSim, pf) -> None:
    with closing(FrankaHand(load_robot(ROBOT_FILE), holding.host, pf)) as hand:
        assert hand.command("close")["grasped"] is True
        os.kill(holding.pid, signal.SIGSTOP)
        try:
            with pytest.raises(DriverError, match="did not finish"):
                hand.command("close", timeout=0.5)
        finally:
            os.kill(holding.pid, signal.SIGCONT)
        assert hand.state()["grasped"] is False  # the hand did not answer: nothing known is held


def test_a_hand_whose_server_restarted_reconnects_before_sending(sim: FrankaSim, pf) -> None:
    cfg = load_robot(ROBOT_FILE)
    with closing(FrankaHand(cfg, sim.host, pf)) as hand:
        assert hand.command("open")["action"] == "open"
        sim.kill()  # the hand's connection is closed under it
        sim.start()
        closed = hand.command("close", 0.02)  # the first command after the restart
        assert closed["action"] == "close" and closed["width"] < 0.03, closed
        assert _hand_connects(sim) == 1


def test_a_reset_renews_the_hand_s_connection(sim: FrankaSim, pf, tmp_path: Path) -> None:
    """A robot that restarted may drop the hand's connection without closing it (a power cycle):
    the arm's reset connects the hand anew before its next command, not in the middle of one."""
    rt = CellRuntime(load_cell(write_cell(tmp_path, sim.host)), clock_mode="realtime")
    hand = None
    try:
        rt.start()
        hand = rt.gripper("franka")
        assert hand.command("open")["action"] == "open"
        before = _hand_connects(sim)
        drv = rt.drivers["franka"]
        drv.inject_fault("drill")
        drv.reset()
        assert drv.fault is None
        assert _hand_connects(sim) == before  # nothing sent yet
        assert hand.command("close", 0.02)["action"] == "close"
        assert _hand_connects(sim) == before + 1
        assert hand.command("open")["action"] == "open"
        assert _hand_connects(sim) == before + 1  # once
    finally:
        if hand is not None:
            hand.close()
        rt.stop()


def test_connecting_and_resetting_leave_the_caller_s_scheduling_alone(sim: FrankaSim, pf) -> None:
    """libfranka's Robot() makes its calling thread SCHED_FIFO 99 where the OS allows it (root here),
    with RealtimeConfig.kIgnore too; every thread and process that thread started afterwards
    inherited it (a test's chromium then starved the machine). The driver restores the caller's
    scheduling; its loop keeps libfranka's priority (no rt_priority here), as it had when it inherited
    it from the connecting thread."""
    import os

    cfg = load_robot(ROBOT_FILE)
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    drv = LibfrankaDriver("franka", 7, sim.host, "ignore", _Clock(), 100.0, cfg.limits, pf)
    try:
        assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
        drv.start()
        while drv.cycles < 5:
            time.sleep(0.01)
        try:  # what libfranka gives a thread on this machine
            top = os.sched_get_priority_max(os.SCHED_FIFO)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(top))
            expected = os.SCHED_FIFO
        except OSError:
            expected = before[0]
        finally:
            os.sched_setscheduler(0, *before)
        assert os.sched_getscheduler(drv._thread.native_id) == expected
        drv.reset()
        assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
    finally:
        drv.close()
