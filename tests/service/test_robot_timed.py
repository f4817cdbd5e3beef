"""RobotService's timestamped `tail` streaming: dropping stale waypoints never costs a plan."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from wosplan.config import load_cell
from wosplan.service import CellService


@pytest.fixture(scope="module")
def cell():
    c = CellService(load_cell(), clock_mode="lockstep")
    c.start(paused=True)
    yield c
    c.stop()


def test_a_failing_drop_trial_keeps_the_first_stretched_plan(cell, monkeypatch):
    fr3 = cell.robot("fr3")
    home = fr3.config.home
    now = cell.now()
    # the first waypoint is far and due soon: only `stretch` meets it; the second is close to it
    q1 = home + 0.4
    q2 = q1 + 0.01
    real_solve = fr3.planner.solve
    calls = []

    def solve(*args, **kwargs):
        sol = real_solve(*args, **kwargs)
        calls.append(sol.applied)
        if len(calls) > 1:  # every trial after the first finds nothing
            return dataclasses.replace(sol, found=False, trajectory=None)
        return sol

    monkeypatch.setattr(fr3.planner, "solve", solve)
    r = fr3.move_joint(
        [(q1.tolist(), None), (q2.tolist(), None)], "tail", times=[now + 0.05, now + 0.09]
    )
    assert calls[0] == "stretch" and len(calls) >= 2  # the drop trial ran, and failed
    assert r.solution.applied == "stretch"
    assert r.extra["dropped_waypoints"] == 0
    np.testing.assert_allclose(r.joint_waypoints, [q1, q2])
