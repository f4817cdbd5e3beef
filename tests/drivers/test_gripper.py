"""The simulated gripper driver: timing vs speed, stop on contact, grasp/release, validation, and
independence from the arm's dispatcher. Lockstep runtime (deterministic), no server."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pybullet as p
import pytest

from wosplan.config.schema import CellConfig
from wosplan.drivers.gripper import STALL_TIME, SimGripper
from wosplan.drivers.world import SimWorld
from wosplan.errors import DriverError, NoGripperError, ValidationError
from wosplan.runtime import SimRuntime

BOX = {"fr3": 0.04, "lite6": 0.03}
"""[m] cube edge per robot: the Franka Hand opens to 80 mm, the Lite 6 gripper to 40 mm."""


@pytest.fixture(scope="module")
def rt(default_cell: CellConfig, cell_of) -> Iterator[SimRuntime]:
    runtime = SimRuntime(cell_of(default_cell, "fr3", "lite6"), clock_mode="lockstep")
    runtime.start(paused=True)
    yield runtime
    runtime.stop()


@pytest.fixture(scope="module")
def grippers(rt: SimRuntime) -> Iterator[dict[str, SimGripper]]:
    gs = {cfg.id: SimGripper(rt.world, cfg) for cfg in rt.cell.robots}
    yield gs
    for g in gs.values():
        g.close()


def run(
    rt: SimRuntime, fn: Callable[..., Any], *args: Any, chunk: float = 0.001, **kw: Any
) -> tuple[Any, float]:
    """Call ``fn`` in a worker thread (as the server does) while advancing the paused lockstep
    runner in ``chunk`` [s] steps; returns (result, simulated seconds until it returned)."""
    out: dict[str, Any] = {}

    def work() -> None:
        try:
            out["result"] = fn(*args, **kw)
        except BaseException as exc:
            out["error"] = exc

    th = threading.Thread(target=work)
    t0 = rt.clock.now()
    th.start()
    deadline = time.monotonic() + 30.0
    while th.is_alive():
        assert time.monotonic() < deadline, "command did not return"
        rt.runner.advance(chunk)
        th.join(0.0005)
    th.join()
    if "error" in out:
        raise out["error"]
    return out["result"], rt.clock.now() - t0


def tcp(world: SimWorld, robot_id: str, frame: str) -> np.ndarray:
    """World position [m] of a robot's link ``frame``."""
    cid, body = world.client_id, world.body_of(robot_id)
    with world.lock:
        for j in range(p.getNumJoints(body, physicsClientId=cid)):
            if p.getJointInfo(body, j, physicsClientId=cid)[12].decode() == frame:
                ls = p.getLinkState(body, j, computeForwardKinematics=True, physicsClientId=cid)
                return np.array(ls[4])
    raise KeyError(frame)


def add_box(world: SimWorld, centre: np.ndarray, size: float, mass: float = 0.05) -> int:
    """A cube of edge ``size`` [m] and ``mass`` [kg] (0: static), friction 1, at ``centre``."""
    cid = world.client_id
    with world.lock:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[size / 2] * 3, physicsClientId=cid)
        b = p.createMultiBody(mass, shape, basePosition=list(map(float, centre)), physicsClientId=cid)
        p.changeDynamics(b, -1, lateralFriction=1.0, physicsClientId=cid)
    return b


def box_between_fingers(rt: SimRuntime, cfg_id: str, frame: str) -> tuple[int, int, float]:
    """A cube of :data:`BOX` edge standing on a static table so that the TCP is 12 mm below its top
    (tool pointing down): returns (box, table, box centre z)."""
    w = rt.world
    c = tcp(w, cfg_id, frame)
    h = BOX[cfg_id] / 2
    zc = c[2] + 0.012 - h
    table_h = zc - h
    table = add_box_table(w, c[:2], table_h)
    box = add_box(w, np.array([c[0], c[1], zc + 1e-4]), BOX[cfg_id])
    rt.runner.advance(0.1)  # settle on the table
    return box, table, zc


def add_box_table(world: SimWorld, xy: np.ndarray, height: float) -> int:
    cid = world.client_id
    with world.lock:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.05, 0.05, height / 2], physicsClientId=cid)
        return p.createMultiBody(0.0, shape, basePosition=[float(xy[0]), float(xy[1]), height / 2],
                                 physicsClientId=cid)


def remove(world: SimWorld, *bodies: int) -> None:
    with world.lock:
        for b in bodies:
            p.removeBody(b, physicsClientId=world.client_id)


def z_of(world: SimWorld, body: int) -> float:
    with world.lock:
        return float(p.getBasePositionAndOrientation(body, physicsClientId=world.client_id)[0][2])


FRAMES = {"fr3": "panda_hand_tcp", "lite6": "link_tcp"}


# -- motion, timing ---------------------------------------------------------------------------------
@pytest.mark.parametrize("robot_id", ["fr3", "lite6"])
def test_open_and_close_take_travel_over_speed_and_close_on_nothing_reaches_width_min(rt, grippers, robot_id):
    g = grippers[robot_id]
    gc = g.gc
    run(rt, g.command, "close")
    res, t_open = run(rt, g.command, "open")
    assert res == {"action": "open", "width": pytest.approx(gc.width_max, abs=5e-4), "grasped": False}
    travel = gc.finger_max - gc.finger_min  # each finger [m]
    assert t_open == pytest.approx(travel / gc.speed, abs=0.02)  # fr3: 0.2 s, lite6: 0.4 s
    res, t_close = run(rt, g.command, "close")
    assert res["action"] == "close" and res["grasped"] is False
    assert res["width"] == pytest.approx(gc.width_min, abs=5e-4)
    assert t_close == pytest.approx(travel / gc.speed, abs=0.02)
    assert g.state() == {"width": res["width"], "grasped": False, "moving": False}


def test_close_stops_at_the_width_asked_and_a_partial_move_is_proportionally_fast(rt, grippers):
    g = grippers["fr3"]
    run(rt, g.command, "open")
    res, t = run(rt, g.command, "close", 0.05)
    assert res["width"] == pytest.approx(0.05, abs=5e-4) and res["grasped"] is False
    assert t == pytest.approx(0.015 / g.gc.speed, abs=0.02)  # 15 mm per finger at 0.2 m/s
    res, _ = run(rt, g.command, "open", 0.06, 5.0)
    assert res["width"] == pytest.approx(0.06, abs=5e-4)


def test_fingers_move_under_their_driver_never_teleported(rt, grippers):
    """Sampled every physics step, the opening changes by at most 2·speed·dt (+ tracking slack)."""
    g = grippers["fr3"]
    run(rt, g.command, "close")
    widths: list[float] = []
    th = threading.Thread(target=g.command, args=("open",))
    th.start()
    while th.is_alive():
        rt.runner.advance(0.001)
        widths.append(g.state()["width"])
    th.join()
    steps = np.abs(np.diff(widths))
    assert steps.max() <= 2 * g.gc.speed * 0.001 * 1.5
    assert widths[-1] == pytest.approx(g.gc.width_max, abs=5e-4)


# -- contact, grasp, release ------------------------------------------------------------------------
@pytest.mark.parametrize("robot_id", ["fr3", "lite6"])
def test_close_on_a_box_stops_on_contact_holds_it_and_open_releases_it(rt, grippers, robot_id):
    w, g = rt.world, grippers[robot_id]
    run(rt, g.command, "open")
    box, table, zc = box_between_fingers(rt, robot_id, FRAMES[robot_id])
    try:
        res, t = run(rt, g.command, "close")
        assert res["grasped"] is True
        assert res["width"] == pytest.approx(BOX[robot_id], abs=1e-3)  # stopped on the box, not at 0
        full = g.gc.finger_max / g.gc.speed
        assert t < full  # stopped early: (width_max − box) / 2 / speed + the stall window
        contact = (g.gc.width_max - BOX[robot_id]) / 2 / g.gc.speed
        assert t == pytest.approx(contact + STALL_TIME, abs=0.03)
        # take the table away: the box stays in the hand
        remove(w, table)
        table = -1
        rt.runner.advance(0.5)
        assert z_of(w, box) == pytest.approx(zc, abs=2e-3)
        assert g.state()["grasped"] is True
        res, _ = run(rt, g.command, "open")
        assert res["grasped"] is False and res["width"] == pytest.approx(g.gc.width_max, abs=5e-4)
        rt.runner.advance(0.5)
        assert z_of(w, box) == pytest.approx(BOX[robot_id] / 2, abs=2e-3)  # dropped to the ground
        assert g.state()["grasped"] is False
    finally:
        remove(w, box, *([table] if table >= 0 else []))


def test_grasped_drops_when_the_object_leaves_the_fingers(rt, grippers):
    w, g = rt.world, grippers["fr3"]
    run(rt, g.command, "open")
    box, table, _ = box_between_fingers(rt, "fr3", FRAMES["fr3"])
    res, _ = run(rt, g.command, "close", force=10.0)
    assert res["grasped"] is True
    remove(w, box, table)
    rt.runner.advance(0.1)  # the fingers close on the empty space, contact checks fail
    st = g.state()
    assert st["grasped"] is False and st["width"] < 0.01


def test_a_close_that_stops_on_a_static_obstacle_on_one_side_is_not_a_grasp(rt, grippers):
    """Only an object touched by both fingers counts: a wall under one finger stalls the close."""
    w, g = rt.world, grippers["fr3"]
    run(rt, g.command, "open")
    c = tcp(w, "fr3", FRAMES["fr3"])
    # the fingers close along the hand's y axis (world ±y at the ready pose); block the left one
    wall = add_box(w, np.array([c[0], c[1] + 0.03, c[2]]), 0.02, mass=0.0)
    try:
        res, _ = run(rt, g.command, "close")
        assert res["grasped"] is False
        # the blocked finger stayed at 40 mm, the free one closed to 0: the close stalled, no grasp
        assert res["width"] == pytest.approx(0.04, abs=1.5e-3)
    finally:
        remove(w, wall)
        run(rt, g.command, "open")


# -- validation ------------------------------------------------------------------------------------
BAD = [
    ({"action": "grab"}, "action"),
    ({"action": ""}, "action"),
    ({"action": None}, "action"),
    ({"action": 1}, "action"),
    ({"action": "close", "width": -0.001}, "width"),
    ({"action": "close", "width": 0.0801}, "width"),
    ({"action": "open", "width": math.nan}, "width"),
    ({"action": "open", "width": math.inf}, "width"),
    ({"action": "open", "width": "wide"}, "width"),
    ({"action": "close", "force": 0.0}, "force"),
    ({"action": "close", "force": -5.0}, "force"),
    ({"action": "close", "force": math.nan}, "force"),
    ({"action": "close", "force": -math.inf}, "force"),
    ({"action": "close", "force": 70.5}, "force"),
    ({"action": "close", "force": True}, "force"),
    ({"action": "close", "force": 1e-12}, "force"),
    ({"action": "open", "force": 0.999}, "force"),
]


@pytest.mark.parametrize(("kwargs", "field"), BAD, ids=[f"{f}={k[f]!r}" for k, f in BAD])
def test_bad_input_raises_a_validation_error_naming_the_field_and_commands_nothing(
    rt, grippers, kwargs, field
):
    g = grippers["fr3"]
    before = g.state()
    gen = g._gen
    with pytest.raises(ValidationError) as ei:
        g.command(**kwargs, timeout=0.1)  # never reaches the wait
    err = ei.value
    assert err.code == "invalid_request" and err.details["field"] == field
    assert field in err.message
    if field == "action":
        assert "'open', 'close'" in err.message
    elif field == "width":
        assert "[0, 0.08]" in err.message
    else:
        assert "[1, 70]" in err.message
    assert g._gen == gen and g.state() == before


def test_a_force_below_min_force_is_refused_naming_the_value_and_the_limit(grippers):
    """At 1e-12 N the simulated fingers do not move, so the command must not be taken."""
    for robot_id, g in grippers.items():
        assert g.gc.min_force == 1.0
        with pytest.raises(ValidationError) as ei:
            g.validate("close", None, 1e-12)
        err = ei.value
        assert err.details["field"] == "force" and err.details["min"] == 1.0
        assert "1e-12 N is below min_force 1 N" in err.message and repr(robot_id) in err.message
        assert g.validate("close", None, 1.0)[2] == 1.0  # the floor itself is accepted


def test_open_to_a_smaller_width_and_close_to_a_larger_one_are_refused(rt, grippers):
    g = grippers["lite6"]
    run(rt, g.command, "close", 0.02)
    w = g.state()["width"]
    gen = g._gen
    for action, width, use in (("open", 0.01, "use close"), ("close", 0.03, "use open")):
        with pytest.raises(ValidationError) as ei:
            g.command(action, width, timeout=0.1)
        err = ei.value
        assert err.details["field"] == "width" and err.details["current_width"] == w
        assert f"would {use[4:]} the fingers" in err.message and use in err.message
    assert g._gen == gen  # nothing commanded
    # within the reach tolerance of the opening now, either action is taken
    res, _ = run(rt, g.command, "close", w + 0.0009)
    res, _ = run(rt, g.command, "open", res["width"] - 0.0009)
    assert res["width"] == pytest.approx(0.02, abs=1e-3)


def test_defaults_and_bounds_are_accepted(grippers):
    g = grippers["fr3"]
    assert g.validate("open") == ("open", 0.08, 20.0)
    assert g.validate("close") == ("close", 0.0, 20.0)
    assert g.validate("close", 0, 70) == ("close", 0.0, 70.0)
    assert g.validate("open", np.float64(0.08), np.float32(1.0)) == ("open", 0.08, 1.0)


def test_a_robot_without_gripper_config_is_refused(rt, default_cell):
    with pytest.raises(NoGripperError) as ei:
        SimGripper(rt.world, default_cell.robot("ur5"))
    assert ei.value.code == "no_gripper"


# -- threading, time ------------------------------------------------------------------------------
def test_a_paused_clock_times_out_with_a_driver_error_and_state_needs_no_world_lock(rt, grippers):
    g = grippers["lite6"]
    t0 = time.monotonic()
    with pytest.raises(DriverError, match=r"did not finish within 0\.2 s of wall time"):
        g.command("open", timeout=0.2)  # the runner is parked: simulated time does not pass
    assert 0.2 <= time.monotonic() - t0 < 2.0
    assert g.state()["moving"] is True
    # state() is served from the hook's cache: it answers while someone holds the world lock
    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with rt.world.lock:
            held.set()
            release.wait(5.0)

    th = threading.Thread(target=hold)
    th.start()
    held.wait(5.0)
    try:
        t1 = time.monotonic()
        st = g.state()
        assert time.monotonic() - t1 < 0.05 and set(st) == {"width", "grasped", "moving"}
    finally:
        release.set()
        th.join()
    run(rt, g.command, "open")  # the timed-out goal is still the target; a new command takes over


def test_a_newer_command_preempts_the_one_in_flight(rt, grippers):
    g = grippers["fr3"]
    run(rt, g.command, "close")
    first: dict[str, Any] = {}
    th = threading.Thread(target=lambda: first.update(g.command("open")))
    th.start()
    rt.runner.advance(0.05)  # half-way open
    res, _ = run(rt, g.command, "close")
    th.join(5.0)
    assert not th.is_alive()
    assert first["action"] == "open" and 0.0 < first["width"] < 0.08
    assert res["width"] == pytest.approx(0.0, abs=5e-4)


def test_a_gripper_command_in_flight_does_not_delay_arm_ticks_in_lockstep(rt, grippers):
    g = grippers["fr3"]
    d = rt.dispatchers["fr3"]
    run(rt, g.command, "close")

    def ticks_over(seconds: float) -> tuple[int, dict[str, np.ndarray]]:
        n0 = d.ticks
        rt.runner.advance(seconds)
        return d.ticks - n0, d.trace.arrays(seconds - 1e-6)

    n_idle, t_idle = ticks_over(0.3)
    th = threading.Thread(target=g.command, args=("open",))
    th.start()
    n_busy, t_busy = ticks_over(0.3)  # the open (0.2 s) is in flight in another thread
    th.join(5.0)
    assert not th.is_alive() and g.state()["width"] == pytest.approx(0.08, abs=5e-4)
    assert n_busy == n_idle == 30
    np.testing.assert_allclose(np.diff(t_busy["t"]), 0.01, atol=1e-9)
    np.testing.assert_allclose(np.diff(t_idle["t"]), 0.01, atol=1e-9)
    # the arm held its pose while the fingers moved
    assert np.abs(t_busy["q"] - t_busy["q_ref"]).max() < 1e-3


@pytest.mark.parametrize("physics", ["thread", "process"])
def test_realtime_gripper_commands_cause_no_missed_arm_ticks(default_cell, cell_of, physics):
    """Real time: missed arm ticks while open, close runs in this thread, against the same
    duration with the gripper idle. On a quiet machine both are 0. On a loaded one (other test runs
    on 2 cores) both windows miss ticks at random: measured at load 4, 11 idle vs 14 busy over
    6 rounds of 40 ticks in a bare process, up to 10 idle vs 41 busy (of 80) inside a pytest run.
    So this test catches a gripper that slows the arm grossly (a heavy hook, a lock held across
    the wait), not jitter: the bound is a quarter of the ticks plus twice the idle baseline."""
    with SimRuntime(cell_of(default_cell, "fr3"), clock_mode="realtime", physics=physics) as rt:
        # in process mode the gripper runs in the physics process; this is its RemoteGripper
        g = SimGripper(rt.world, rt.cell.robot("fr3")) if physics == "thread" else rt.sim.grippers["fr3"]
        try:
            rt.start()
            d = rt.dispatchers["fr3"]
            time.sleep(0.2)  # let the threads settle
            idle = busy = 0
            for _ in range(2):
                m0 = d.metrics()["missed_ticks"]
                time.sleep(0.4)
                m1 = d.metrics()["missed_ticks"]
                t0 = rt.clock.now()
                for action in ("open", "close"):  # from closed: 2 × 0.2 s
                    assert g.command(action, timeout=5.0)["action"] == action
                elapsed = rt.clock.now() - t0
                # about the travel time: more when a loaded machine makes physics drop steps, and up
                # to a few ticks less when the physics catches up after a stall (its steps then run
                # faster than the wall clock; seen once: 0.362 s for 0.4 s of travel)
                assert 0.3 <= elapsed < 1.5
                idle += m1 - m0
                busy += d.metrics()["missed_ticks"] - m1
            assert busy <= 20 + 2 * idle, (busy, idle)  # 20 = 25 % of the 80 ticks under commands
            assert d.fault is None
        finally:
            g.close()
            g.close()  # idempotent


def test_close_wakes_a_waiting_command(default_cell, cell_of):
    with SimRuntime(cell_of(default_cell, "fr3"), clock_mode="lockstep") as rt:
        rt.start(paused=True)
        g = SimGripper(rt.world, rt.cell.robot("fr3"))
        err: list[BaseException] = []

        def work() -> None:
            try:
                g.command("open", timeout=10.0)
            except BaseException as exc:
                err.append(exc)

        th = threading.Thread(target=work)
        th.start()
        time.sleep(0.05)
        g.close()
        th.join(2.0)
        assert not th.is_alive()
        assert isinstance(err[0], DriverError) and "shut down" in err[0].message
        with pytest.raises(DriverError, match="shut down"):
            g.command("close")
