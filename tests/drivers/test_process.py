"""The physics process: shared-memory read/write, the shared robot clock, fault drills, grippers,
errors from the child, a child that dies, and a clean stop (real time, a real child process)."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading
import time

import numpy as np
import pytest

from wosplan.dispatch.clock import RealtimeClock
from wosplan.drivers.process import PHYSICS_NICE, SimProcess, supported
from wosplan.errors import ConfigError, DriverError, ValidationError
from wosplan.runtime import SimRuntime

pytestmark = pytest.mark.skipif(not supported(), reason="the physics process needs POSIX")


def _shm_files() -> set[str]:
    if not os.path.isdir("/dev/shm"):
        return set()
    return {f for f in os.listdir("/dev/shm") if f.startswith("wosplan-sim-")}


def _wait(pred, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture(scope="module")
def sim(default_cell, cell_of):
    """One child with fr3 (position driver, gripper) and ur5 (torque PID), stepping in real time."""
    clock = RealtimeClock()
    before = set(threading.enumerate())
    s = SimProcess(cell_of(default_cell, "fr3", "ur5"), clock)
    s.start()
    yield s, clock
    s.close()
    assert not s.alive
    assert set(threading.enumerate()) == before  # the link thread is joined


def test_references_reach_the_child_and_states_come_back(sim) -> None:
    s, clock = sim
    d = s.drivers["fr3"]
    assert _wait(lambda: s.steps > 50)
    # the child steps on this process's robot clock: ~1 kHz since its start, never ahead of it
    steps, now = s.steps, clock.now()
    assert steps * 0.001 <= now + 0.002
    q0, _ = d.read()
    target = q0.copy()
    target[0] += 0.1
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:  # a dispatcher would write every tick; hold the target
        d.write(target, np.zeros(7), np.zeros(7))
        time.sleep(0.01)
    q1, qd1 = d.read()
    assert abs(q1[0] - target[0]) < 2e-3 and np.abs(q1[1:] - q0[1:]).max() < 2e-3
    assert np.abs(qd1).max() < 0.05  # settled
    # the torque-controlled arm in the same child holds its home under gravity
    qu, _ = s.drivers["ur5"].read()
    np.testing.assert_allclose(qu, s.cell.robot("ur5").home, atol=5e-3)


def test_the_child_yields_the_cores_to_the_daemon(sim) -> None:
    """Without rt_priority every thread of the physics process runs at PHYSICS_NICE above the
    daemon's nice value (the physics thread included: it inherits it)."""
    s, _clock = sim
    tids = [int(t) for t in os.listdir(f"/proc/{s.pid}/task")]
    assert len(tids) >= 2  # the main thread and the physics thread at least
    ours = os.getpriority(os.PRIO_PROCESS, 0)
    assert {os.getpriority(os.PRIO_PROCESS, t) for t in tids} == {min(19, ours + PHYSICS_NICE)}


def test_a_fault_drill_blocks_read_and_write_until_reset(sim) -> None:
    s, _ = sim
    d = s.drivers["fr3"]
    d.inject_fault("servo overheated")
    with pytest.raises(DriverError, match="servo overheated"):
        d.read()
    with pytest.raises(DriverError, match="servo overheated"):
        d.write(np.zeros(7), np.zeros(7), np.zeros(7))
    assert s.drivers["ur5"].fault is None  # the other robot is untouched
    d.reset()
    assert d.fault is None
    q, _ = d.read()
    time.sleep(0.2)
    np.testing.assert_allclose(d.read()[0], q, atol=1e-3)  # reset holds the current position
    assert d.fault is None  # the drill's fault report from the child did not come back after reset


def test_gripper_commands_run_in_the_child_and_its_errors_come_back_typed(sim) -> None:
    s, _ = sim
    assert set(s.grippers) == {"fr3"}  # ur5 has none
    g = s.grippers["fr3"]
    out = g.command("open", timeout=5.0)
    assert out["action"] == "open" and out["width"] > 0.07 and out["grasped"] is False
    st = g.state()
    assert st["width"] > 0.07 and st["moving"] is False
    with pytest.raises(ValidationError) as info:
        g.command("close", width=5.0)
    assert info.value.details["field"] == "width" and info.value.details["max"] == pytest.approx(0.08)
    with pytest.raises(ValidationError, match="action"):
        g.command("squeeze")


def test_a_child_that_dies_faults_every_robot_and_stops_cleanly(default_cell, cell_of) -> None:
    s = SimProcess(cell_of(default_cell, "lite6"), RealtimeClock())
    s.start()
    d = s.drivers["lite6"]
    d.read()
    os.kill(s.pid, signal.SIGKILL)
    assert _wait(lambda: d.fault is not None)
    assert "exited" in d.fault
    with pytest.raises(DriverError, match="exited"):
        d.read()
    with pytest.raises(DriverError) as info:
        d.reset()
    assert info.value.details["robot_id"] == "lite6"  # named as the wire names robots
    s.close()
    s.close()  # idempotent


def test_a_world_the_child_cannot_build_raises_the_childs_error(default_cell, cell_of) -> None:
    bad = dataclasses.replace(cell_of(default_cell, "lite6"), physics_dt=0.01)
    with pytest.raises(ConfigError, match="physics_dt"):
        SimProcess(bad, RealtimeClock())


def test_process_physics_needs_the_realtime_clock(default_cell, cell_of) -> None:
    with pytest.raises(ValidationError, match="physics"):
        SimRuntime(cell_of(default_cell, "lite6"), clock_mode="lockstep", physics="process")
    with pytest.raises(ValidationError, match="physics"):
        SimRuntime(cell_of(default_cell, "lite6"), clock_mode="realtime", physics="elsewhere")  # type: ignore[arg-type]


# -- how the pipe and the shared block fail: torn reads, timeouts, hangs, stray messages, signals, leftovers
def test_a_reader_never_returns_a_torn_state(default_cell, cell_of) -> None:
    """A writer stopped mid-write (odd counter) leaves the reader on its last consistent copy."""
    s = SimProcess(cell_of(default_cell, "ur5"), RealtimeClock())  # not started: nobody writes
    try:
        d = s.drivers["ur5"]
        q, qd = d.read()
        i = d._meas_seq
        saved = int(s.seqs[i])
        s.seqs[i] = saved + 1  # stand in for the child: counter odd, half the slot rewritten
        s.floats[s.layout.meas["ur5"]][:3] = 99.0
        q2, qd2 = d.read()
        assert not np.any(q2 == 99.0)
        np.testing.assert_array_equal(q2, q)
        np.testing.assert_array_equal(qd2, qd)
        s.seqs[i] = saved + 2  # the write completes: now the new values are consistent
        assert (d.read()[0][:3] == 99.0).all()
    finally:
        s.close()


def test_a_message_the_child_cannot_handle_is_an_error_not_a_crash(sim) -> None:
    s, _ = sim
    with pytest.raises(DriverError):
        s.call("reset", "no-such-robot")
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="unknown operation"):  # answered, not left to time out
        s.call("no-such-op", "fr3", timeout=5.0)
    assert time.monotonic() - t0 < 2.0
    assert s.alive and s.drivers["fr3"].fault is None


def test_gripper_timeout_reaches_the_child(default_cell, cell_of) -> None:
    s = SimProcess(cell_of(default_cell, "fr3"), RealtimeClock())  # not started: fingers frozen
    try:
        t0 = time.monotonic()
        with pytest.raises(DriverError) as info:
            s.grippers["fr3"].command("open", timeout=0.5)
        assert time.monotonic() - t0 < 3.0  # the child's own 0.5 s, not its 10 s default
        assert info.value.details.get("timeout") == 0.5 and info.value.details.get("action") == "open"
    finally:
        s.close()


def test_a_hung_child_faults_its_robots_and_sigterm_to_it_is_ignored(default_cell, cell_of) -> None:
    before = _shm_files()
    s = SimProcess(cell_of(default_cell, "lite6"), RealtimeClock())
    try:
        assert _shm_files() == before  # the shared file is unlinked from the start: nothing to leak
        s.start()
        d = s.drivers["lite6"]
        assert _wait(lambda: s.steps > 10)
        os.kill(s.pid, signal.SIGTERM)  # a service manager's SIGTERM to the group: the daemon's to handle
        time.sleep(0.3)
        assert s.alive
        d.read()
        os.kill(s.pid, signal.SIGSTOP)  # hung: alive, but no step
        try:
            with pytest.raises(DriverError, match="no step"):
                end = time.monotonic() + 5.0
                while time.monotonic() < end:
                    d.read()
                    time.sleep(0.05)
        finally:
            os.kill(s.pid, signal.SIGCONT)
        assert _wait(lambda: s.steps > 0)
        d.reset()  # stepping again: reset clears the fault
        assert d.fault is None
        d.read()
    finally:
        s.close()
    assert not s.alive


def test_the_groups_metrics_read_the_childs_step_counters(default_cell, cell_of) -> None:
    """In real time with the physics in a child, the pybullet family's counters are the child's
    (its step count only grows: it is read again after the group's reading)."""
    with SimRuntime(cell_of(default_cell, "fr3"), physics="process") as rt:
        assert rt.group_metrics() == {"pybullet": {"physics_steps": 0, "physics_missed_steps": 0}}
        rt.start()
        assert _wait(lambda: rt.group_metrics()["pybullet"]["physics_steps"] > 100)
        m = rt.group_metrics()["pybullet"]
        assert 100 < m["physics_steps"] <= rt.sim.steps


def test_the_childs_output_goes_to_the_daemons_log_and_never_blocks_it(sim, caplog) -> None:
    """The child's stdout and stderr are one pipe the daemon drains into its log: what the child
    prints (here written into that pipe from outside) arrives line by line, in order, and more
    than a pipe's buffer of it gets through."""
    import logging

    s, _clock = sim
    out, err = (os.readlink(f"/proc/{s.pid}/fd/{n}") for n in (1, 2))
    assert out == err and out.startswith("pipe:")
    caplog.set_level(logging.INFO, logger="wosplan.sim")
    line = "x" * 1000
    data = b"".join(f"{i} {line}\n".encode() for i in range(300))  # 300 kB: more than a pipe holds
    fd = os.open(f"/proc/{s.pid}/fd/2", os.O_WRONLY | os.O_NONBLOCK)  # the child's own pipe
    try:
        sent, end = 0, time.monotonic() + 10.0
        while sent < len(data) and time.monotonic() < end:  # (a pipe nobody drains stays full)
            try:
                sent += os.write(fd, data[sent:])
            except BlockingIOError:
                time.sleep(0.005)
    finally:
        os.close(fd)
    assert sent == len(data)

    def forwarded() -> list[logging.LogRecord]:
        return [r for r in list(caplog.records) if line in r.message]

    assert _wait(lambda: len(forwarded()) == 300)
    got = forwarded()
    assert [r.message for r in got] == [f"physics process {s.pid}: {i} {line}" for i in range(300)]
    assert {r.levelno for r in got} == {logging.WARNING}


def test_the_childs_log_records_reach_the_daemons_log_with_their_level(sim, caplog) -> None:
    """The child's logging handler sends each record as a message; the daemon logs it at the
    record's level, prefixed with the child's pid."""
    import logging

    from wosplan.drivers.process import _ToDaemon

    sent: list[tuple] = []
    h = _ToDaemon(sent.append)
    name = "wosplan.dispatch.priority"
    h.handle(logging.LogRecord(name, logging.ERROR, __file__, 1, "refused %s", ("fifo",), None))
    assert sent == [("log", logging.ERROR, f"{name}: refused fifo")]
    s, _clock = sim
    caplog.set_level(logging.INFO, logger="wosplan.sim")
    s._child_log(sent[0])
    (got,) = [r for r in caplog.records if "refused fifo" in r.message]
    assert got.levelno == logging.ERROR and got.message == f"physics process {s.pid}: {name}: refused fifo"
