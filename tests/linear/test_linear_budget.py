"""A request whose planning would run long is answered with an error within its budget, and the
robot's next request is served (:mod:`wosplan.planning.budget`).

The FR3's straight line from the home TCP to its mirror (-x, -y) in 3 s passes the base axis: the
linear mode inserts many poses and joints 1 and 7 must turn fast. Under ``stretch`` its duration
search once held the FR3's planning thread for minutes. The robot's planner here has its
deadline off and a smaller work budget, so the outcome depends on the work counter only.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from wosplan.kinematics.model import RobotModel

RID = "fr3"


@pytest.fixture
def fr3(server):
    planner = server.cell.robot(RID).planner
    before = planner.options
    planner.options = dataclasses.replace(before, deadline_s=None, work_budget=10_000_000)
    try:
        yield server
    finally:
        planner.options = before


@pytest.mark.timeout(300)
def test_a_line_too_long_to_plan_is_refused_and_the_next_move_is_served(fr3) -> None:
    server = fr3
    rs = server.cell.robot(RID)
    home = RobotModel(rs.config).pose_list(np.asarray(rs.config.home, dtype=float))
    q_before = server.state(RID)["q_ref"]
    mirror = [-home[0], -home[1], *home[2:]]
    body = {
        "waypoints": [{"pose": mirror, "duration": 3.0}],
        "path": {"mode": "linear"},
        "on_infeasible": "stretch",
    }
    r = server.post(f"/v1/robots/{RID}/rt-move-cartesian", body)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "infeasible", err
    # the search stopped at the budget (it ran on for minutes without one) and says so
    assert err["details"]["budget"]["reason"] == "effort", err
    assert err["details"]["budget"]["spent"] <= 12_000_000, err  # a reduced build over, at most
    assert "planning stopped early" in err["message"], err
    assert server.state(RID)["q_ref"] == q_before  # nothing changed
    # the planning thread is free: a normal move on the same robot plans and runs to the end
    target = [home[0], home[1] + 0.05, home[2] - 0.05, *home[3:]]
    r = server.post(f"/v1/robots/{RID}/rt-move-cartesian", {"waypoints": [{"pose": target, "duration": 1.5}]})
    assert r.status_code == 200, r.text
    ans = r.json()
    server.advance(ans["start_time"] + ans["duration"] - server.now() + 0.1)
    assert server.ok("GET", f"/v1/robots/{RID}/motions/{ans['motion_id']}")["status"] == "succeeded"
    np.testing.assert_allclose(server.state(RID)["q_ref"], ans["joint_waypoints"][-1], atol=1e-12)
