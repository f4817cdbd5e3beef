"""What one linear-mode request may cost: a motion too long for the deviation check is refused
before any IK or planning, the check holds one chunk of samples at a time, and every round of a
request plans and checks from one budget (:mod:`wosplan.service.linear`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from wosplan.errors import InfeasibleError
from wosplan.kinematics.model import RobotModel
from wosplan.kinematics.poses import parse_pose
from wosplan.planning.budget import Budget
from wosplan.service import linear
from wosplan.service.linear import MAX_CHECK_SAMPLES, PathOptions

RID = "fr3"


def _home(server) -> list[float]:
    rs = server.cell.robot(RID)
    return RobotModel(rs.config).pose_list(np.asarray(rs.config.home, dtype=float))


def _calls(monkeypatch, obj, name: str) -> list:
    """Record the calls of ``obj.name`` (args, kwargs), still calling it."""
    calls: list = []
    inner = getattr(obj, name)

    def spy(*args, **kw):
        calls.append((args, kw))
        return inner(*args, **kw)

    monkeypatch.setattr(obj, name, spy)
    return calls


def test_chunks_cover_the_range_in_pieces_of_at_most_the_size() -> None:
    assert list(linear._chunks(10, 4)) == [(0, 4), (4, 8), (8, 10)]
    assert list(linear._chunks(4, 4)) == [(0, 4)]
    assert list(linear._chunks(0, 4)) == []


def test_a_very_long_linear_request_is_refused_up_front_and_a_stop_after_it_is_served(server, monkeypatch):
    svc = server.cell.robot(RID)
    home = _home(server)
    r = server.post(
        f"/v1/robots/{RID}/rt-move-joint", {"waypoints": [{"q": list(svc.config.home), "duration": 0.5}]}
    )
    assert r.status_code == 200, r.text
    server.advance(0.7)
    marched = _calls(monkeypatch, svc.linear, "prepare")
    planned = _calls(monkeypatch, svc.planner, "plan")
    before = server.state(RID)["q_ref"]
    # 24 waypoints, 1 cm apart, an hour each: 24 h of motion, 1.7e7 deviation samples at 100 Hz
    wps = [{"pose": [home[0], home[1] + 0.01 * (i % 2), *home[2:]], "duration": 3600.0} for i in range(1, 25)]
    r = server.post(f"/v1/robots/{RID}/rt-move-cartesian", {"waypoints": wps, "path": {"mode": "linear"}})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_request", err
    assert err["details"]["field"] == "path", err
    assert err["details"]["cap"] == MAX_CHECK_SAMPLES and err["details"]["count"] > MAX_CHECK_SAMPLES, err
    assert str(MAX_CHECK_SAMPLES) in err["message"], err
    assert marched == [] and planned == []  # refused before the IK march and any planning
    assert server.state(RID)["q_ref"] == before
    # the robot's planning thread is free: a stop sent next is planned and served
    r = server.post(f"/v1/robots/{RID}/stop")
    assert r.status_code == 200, r.text
    ans = r.json()
    server.advance(ans["start_time"] + ans["duration"] - server.now() + 0.1)
    assert server.ok("GET", f"/v1/robots/{RID}/motions/{ans['motion_id']}")["status"] == "succeeded"


def test_a_linear_request_just_within_the_cap_is_planned(server):
    svc = server.cell.robot(RID)
    longest = (MAX_CHECK_SAMPLES - 1) // 2 / svc.config.control_hz
    assert svc.linear.check_samples(longest) <= MAX_CHECK_SAMPLES < svc.linear.check_samples(longest + 0.01)
    svc.linear.check_length(longest)  # no error


def _line_request(server, chunk: int, monkeypatch) -> tuple[dict, list[int], list]:
    """Plan (no offer) a 10 cm line from the home pose at rest in 1.5 s with CHECK_CHUNK = chunk;
    the report, the sizes of the FK batches the check took, and the planner's calls."""
    svc = server.cell.robot(RID)
    home = _home(server)
    monkeypatch.setattr(linear, "CHECK_CHUNK", chunk)
    sizes: list[int] = []
    tcp = svc.linear._tcp
    monkeypatch.setattr(svc.linear, "_tcp", lambda Q: (sizes.append(len(Q)), tcp(Q))[1])
    planned = _calls(monkeypatch, svc.planner, "plan")
    state = np.zeros((3, svc.config.dof))
    state[0] = svc.config.home
    target = parse_pose([home[0], home[1] + 0.1, *home[2:]], 0)
    prep = svc.linear.prepare([target], state, PathOptions(mode="linear"))
    _, _, report = svc.linear.plan(prep, state, np.array([1.5]), start_time=0.0, policy="reject")
    monkeypatch.undo()
    return report, sizes, planned


def test_the_check_holds_at_most_one_chunk_of_samples_and_finds_what_a_whole_check_finds(server, monkeypatch):
    small, sizes, _ = _line_request(server, 64, monkeypatch)
    whole, whole_sizes, _ = _line_request(server, 1 << 20, monkeypatch)
    assert max(sizes) <= 64 and len(sizes) > len(whole_sizes)
    assert sum(sizes) == small["checked_samples"] * (small["refinements"] + 1)
    for key in ("checked_samples", "inserted_waypoints", "refinements"):
        assert small[key] == whole[key], key
    for key in ("deviation", "rotation"):  # the same samples, sampled in other batches
        assert small[key] == pytest.approx(whole[key], rel=1e-9, abs=1e-15), key


def test_every_round_of_a_linear_request_plans_from_one_budget(server, monkeypatch):
    report, _, planned = _line_request(server, linear.CHECK_CHUNK, monkeypatch)
    budgets = [kw["budget"] for _, kw in planned]
    assert len(budgets) == report["refinements"] + 1
    assert all(isinstance(b, Budget) and b is budgets[0] for b in budgets)
    # the checks were paid from it too
    assert budgets[0].spent >= report["checked_samples"] * linear.CHECK_SAMPLE_WORK


def test_a_linear_request_whose_budget_cannot_pay_the_check_is_refused_saying_so(server, monkeypatch):
    svc = server.cell.robot(RID)
    opts = svc.planner.options
    # enough for the planner (the line plans on the fast path) and 100 samples, not 301
    monkeypatch.setattr(
        svc.planner,
        "options",
        dataclasses.replace(opts, deadline_s=None, work_budget=100 * linear.CHECK_SAMPLE_WORK),
    )
    home = _home(server)
    state = np.zeros((3, svc.config.dof))
    state[0] = svc.config.home
    target = parse_pose([home[0], home[1] + 0.1, *home[2:]], 0)
    prep = svc.linear.prepare([target], state, PathOptions(mode="linear"))
    with pytest.raises(InfeasibleError) as info:
        svc.linear.plan(prep, state, np.array([1.5]), start_time=0.0, policy="reject")
    d = info.value.details
    assert d["budget"]["reason"] == "effort", d
    assert d["budget"]["spent"] <= d["budget"]["limit"], d
    assert "planning stopped early" in info.value.message


def test_a_timed_linear_request_too_far_ahead_is_refused_up_front(server, monkeypatch):
    home = _home(server)
    marched = _calls(monkeypatch, server.cell.robot(RID).linear, "prepare")
    t = server.now() + 1000.0  # 1000 s of motion from now, 2e5 samples at 100 Hz
    body = {
        "waypoints": [{"pose": [home[0], home[1] + 0.01, *home[2:]], "time": t}],
        "path": {"mode": "linear"},
    }
    r = server.post(f"/v1/robots/{RID}/rt-move-cartesian", body)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_request" and err["details"]["field"] == "path", err
    assert err["details"]["cap"] == MAX_CHECK_SAMPLES, err
    assert marched == []
