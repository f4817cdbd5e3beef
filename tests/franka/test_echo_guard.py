"""The 1 kHz loop against the robot's own history: a robot that records a late command over the
whole gap (franka-sim does, under load) must not see an acceleration or jerk beyond its limits.

Deterministic: a small FCI model in the test (``FakeFci``) runs the driver's real ``_loop`` in
lockstep, differencing every command against its history the way the robot does and echoing it
as ``q_d, dq_d, ddq_d``.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from wosplan.drivers.libfranka.driver import CYCLE, DELAY, EchoGuard, LibfrankaDriver
from wosplan.planning.limits import JointLimits

FR3_ACC, FR3_JERK = 10.0, 5000.0  # libfranka's kMaxJointAcceleration / kMaxJointJerk (FR3)
LIM = JointLimits(np.full(7, -2.7), np.full(7, 2.7), np.full(7, 2.6), np.full(7, 9.0), np.full(7, 4500.0))
Q0 = np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8])


class _Dur:
    def __init__(self, s: float) -> None:
        self.s = s

    def to_sec(self) -> float:
        return self.s


class FakeFci:
    """A joint-position motion as the FCI runs it: each command differenced at 1 ms against the
    history (q_d, dq_d, ddq_d), missed cycles extrapolated at frozen acceleration. ``late`` maps a
    cycle to k: the command answering it is recorded over k cycles back to the last recorded one
    (franka-sim's late datagram after a gap), after k - 1 cycles the client missed."""

    def __init__(self, late: dict[int, int], stop_after: int) -> None:
        self.late, self.stop_after = late, stop_after
        self.h = [Q0.copy(), np.zeros(7), np.zeros(7)]
        self.t = 0.0
        self.n = 0
        self.first = True
        self.worst = np.zeros(2)  # the largest |acceleration|, |jerk| any command reached
        self.sent: dict[int, np.ndarray] = {}  # robot cycle -> command
        self.driver: LibfrankaDriver | None = None
        self._gap = 1

    def _state(self) -> types.SimpleNamespace:
        q, v, a = (x.astype(np.float32).astype(float) for x in self.h)  # float32 on the wire
        return types.SimpleNamespace(
            q=self.h[0].copy(),
            dq=self.h[1].copy(),
            q_d=q,
            dq_d=v,
            ddq_d=a,
            robot_mode=types.SimpleNamespace(name="kMove"),
            control_command_success_rate=1.0,
        )

    def readOnce(self):  # noqa: N802 (pylibfranka's name)
        self.n += 1
        k = self.late.get(self.n, 1)
        self._gap = k
        self.t += k * CYCLE
        if self.n >= self.stop_after:
            self.driver._stop.set()
        return self._state(), _Dur(k * CYCLE)

    def writeOnce(self, cmd) -> None:  # noqa: N802
        c = np.array(cmd.q, dtype=float)
        self.sent[round(self.t / CYCLE)] = c
        q, v, a = self.h
        if self.first:
            self.first = False
            self.h = [c, np.zeros(7), np.zeros(7)]
            return
        h = self._gap * CYCLE  # the late command: over the whole gap (1 cycle normally)
        v1 = (c - q) / h
        a1 = (v1 - v) / h
        j1 = (a1 - a) / h
        if self._gap == 1:  # what the reflexes judge (the late command's own step is lenient)
            self.worst = np.maximum(self.worst, [np.abs(a1).max(), np.abs(j1).max()])
        self.h = [c, v1, a1]


class FakePf:
    class RealtimeConfig:
        kEnforce, kIgnore = "enforce", "ignore"  # noqa: N815 (pylibfranka's names)

    class ControllerMode:
        JointImpedance = "impedance"

    class JointPositions:
        def __init__(self, q: list[float]) -> None:
            self.q, self.motion_finished = q, False

    def __init__(self, fci: FakeFci) -> None:
        fci_ = fci

        class Robot:
            def __init__(self, host: str, rt: str) -> None:
                pass

            def read_once(self):
                return fci_._state()

            def start_joint_position_control(self, mode: str) -> FakeFci:
                return fci_

        self.Robot = Robot


class _Clock:
    def __init__(self, fci: FakeFci) -> None:
        self.fci = fci

    def now(self) -> float:
        return self.fci.t + DELAY  # the references are on time


def _run(late: dict[int, int]) -> FakeFci:
    """Joint 1 on a 0.3 rad minimum-jerk move over 1 s, referenced at 100 Hz, with the robot
    recording the commands of the cycles in ``late`` over their gaps."""
    fci = FakeFci(late, stop_after=1100)
    drv = LibfrankaDriver("franka", 7, "fake", "ignore", _Clock(fci), 100.0, LIM, FakePf(fci))
    fci.driver = drv
    for k in range(102):
        x = min(k / 100, 1.0)
        q, v, a = Q0.copy(), np.zeros(7), np.zeros(7)
        q[0] += 0.3 * (10 * x**3 - 15 * x**4 + 6 * x**5)
        v[0] = 0.3 * (30 * x**2 - 60 * x**3 + 30 * x**4) * (k <= 100)
        a[0] = 0.3 * (60 * x - 180 * x**2 + 120 * x**3) * (k <= 100)
        drv._refs.append((0.002 + k / 100, q, v, a))
    drv._loop(Q0)
    assert drv.fault is None
    return fci


def test_a_late_command_recorded_over_its_gap_keeps_the_reflex_limits() -> None:
    # at 1.7 rad/s² (cycle 200) and 0.4 rad/s² (cycle 600): gaps of 8 and 19 cycles, as logged
    # from franka-sim on a loaded machine (it reported 6807 rad/s³ and 17.4 rad/s² there)
    fci = _run({200: 8, 600: 19})
    acc, jerk = fci.worst
    assert acc <= FR3_ACC and jerk <= FR3_JERK, (acc, jerk)
    # and the arm still goes where the plan goes: back on it within 0.1 s, at rest at its end
    last = fci.sent[max(fci.sent)]
    assert abs(last[0] - (Q0[0] + 0.3)) < 1e-9, last[0] - Q0[0]


def test_with_the_history_as_commanded_the_plan_goes_out_unchanged() -> None:
    plain = _run({})
    lost = _run({300: 3})  # missed cycles the robot extrapolated: no correction either
    assert plain.worst[0] <= LIM.a_max[0] * 1.01 and plain.worst[1] <= LIM.j_max[0] * 1.01, plain.worst
    assert lost.worst[1] < FR3_JERK
    g = EchoGuard(Q0)
    p = Q0.copy()
    for n in range(1, 50):
        p = p + 1e-4 * n * np.ones(7) * CYCLE
        echo = [x.astype(np.float32) for x in g.m]
        assert np.array_equal(g.command(p, 1, echo), p)
    assert g.corrections == 0


@pytest.mark.parametrize("gap", [2, 5, 12, 19])
def test_the_correction_returns_to_the_plan(gap: int) -> None:
    fci = _run({400: gap})
    acc, jerk = fci.worst
    assert acc <= FR3_ACC and jerk <= FR3_JERK, (gap, acc, jerk)
    # close to the plan meanwhile, and the plan itself again within 0.1 s of the late command
    ref = _run({})
    off = {n: abs(c[0] - ref.sent[n][0]) for n, c in fci.sent.items() if n in ref.sent}
    assert max(off.values()) < 5e-4, max(off.values())
    assert max(v for n, v in off.items() if n > 400 + gap + 100) < 1e-8
