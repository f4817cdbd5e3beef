"""``"path": {"mode": "linear"}`` on rt-move-cartesian: straight segments within a bound.

Every check here is independent of the daemon's own: FK (a fresh RobotModel) of the references the
dispatcher sent (``/trace`` q_ref, one row per control tick) or of the planned trajectory, and the
distance to the straight segment computed here. The lockstep clock only moves when a test
advances it, so every run is deterministic.

Tracking error, which bounds how far the executed path may be from the planned one, is measured on
the joint-mode run of the same waypoints: the largest TCP distance between FK(measured q) and
FK(q_ref) at the same tick.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pinocchio as pin
import pytest
from server_util import assert_continuous, rows_at
from websockets.sync.client import connect

from wosplan.kinematics.model import RobotModel
from wosplan.kinematics.poses import rpy_to_matrix

ROBOTS = ("fr3", "lite6", "ur5")
BOUND = 0.0005  # [m]
DWELL = 0.2  # [s] waypoint 0 is the line's start, where the arm rests
LINE_TIME = 1.5  # [s] for the 0.3 m line


def _model(server, rid: str) -> RobotModel:
    return RobotModel(server.cell.robot(rid).config)


def _tcp(model: RobotModel, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) and rotations (n, 3, 3) of the TCP at joint rows Q."""
    P, R = np.empty((len(Q), 3)), np.empty((len(Q), 3, 3))
    for k, q in enumerate(Q):
        R[k], P[k] = model.fk_rp(q)
    return P, R


def _segment_distance(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    u = np.clip((P - a) @ d / max(float(d @ d), 1e-18), 0.0, 1.0)
    return np.linalg.norm(P - (a + u[:, None] * d), axis=1)


def _line(home: list[float], n: int) -> tuple[np.ndarray, list[dict]]:
    """The 0.3 m line along base y through the home pose, as n waypoints (the first: its start A)."""
    A = np.array(home[:3]) + np.array([0.0, -0.15, 0.0])
    wps = [{"pose": [*A, *home[3:]], "duration": DWELL}]
    for i in range(1, n):
        p = A + np.array([0.0, 0.3 * i / (n - 1), 0.0])
        wps.append({"pose": [*p, *home[3:]], "duration": round(LINE_TIME / (n - 1), 2)})
    return A, wps


def _move(server, rid: str, body: dict) -> dict:
    r = server.post(f"/v1/robots/{rid}/rt-move-cartesian", body)
    assert r.status_code == 200, r.text
    return r.json()


def _run(server, rid: str, body: dict) -> tuple[dict, dict[str, np.ndarray]]:
    """Send a move, advance past its end, return the answer and its trace rows (start..end)."""
    ans = _move(server, rid, body)
    server.advance(ans["duration"] + 0.3)
    tr = server.trace(rid, last=ans["duration"] + 1.0)
    t0, t1 = ans["start_time"], ans["start_time"] + ans["duration"]
    keep = (tr["t"] >= t0 - 1e-9) & (tr["t"] <= t1 + 1e-9)
    return ans, {k: v[keep] for k, v in tr.items()}


def _to_rest_at(server, rid: str, pose: list[float]) -> None:
    _run(server, rid, {"waypoints": [{"pose": pose, "duration": 1.5}]})
    assert np.abs(np.asarray(server.state(rid)["qd_ref"])).max() == 0.0


def _planned_deviation(model, tr, ans, wps, start_pose) -> float:
    """Largest distance of FK(q_ref) at the ticks from the segment the tick's time falls in."""
    P, _ = _tcp(model, tr["q_ref"])
    ends = np.cumsum([w["duration"] for w in wps]) + ans["start_time"]
    pts = [np.asarray(start_pose[:3])] + [np.asarray(w["pose"][:3]) for w in wps]
    seg = np.minimum(np.searchsorted(ends, tr["t"] - 1e-9), len(wps) - 1)
    out = 0.0
    for i in range(len(wps)):
        rows = seg == i
        if rows.any():
            out = max(out, float(_segment_distance(P[rows], pts[i], pts[i + 1]).max()))
    return out


def _executed_deviation(model, tr, wps, start_pose) -> float:
    """Largest distance of FK(measured q) from the polyline (the arm lags its reference a little)."""
    P, _ = _tcp(model, tr["q"])
    pts = [np.asarray(start_pose[:3])] + [np.asarray(w["pose"][:3]) for w in wps]
    d = np.min([_segment_distance(P, a, b) for a, b in itertools.pairwise(pts)], axis=0)
    return float(d.max())


def _tracking(model, tr) -> float:
    P, _ = _tcp(model, tr["q"])
    Pr, _ = _tcp(model, tr["q_ref"])
    return float(np.linalg.norm(P - Pr, axis=1).max())


def _assert_limits(server, rid: str, tr: dict[str, np.ndarray]) -> None:
    cfg = server.cell.robot(rid).config
    lim = cfg.limits
    assert (tr["q_ref"] >= lim.q_min - 1e-9).all() and (tr["q_ref"] <= lim.q_max + 1e-9).all()
    assert (np.abs(tr["qd_ref"]) <= np.asarray(lim.v_max) * (1 + 1e-6)).all()
    assert (np.abs(tr["qdd_ref"]) <= np.asarray(lim.a_max) * (1 + 1e-6)).all()
    if lim.j_max is not None:
        # the mean jerk over each tick is at most the largest jerk
        assert_continuous(tr, lim, cfg.control_hz, slack=1.0 + 1e-6)


@pytest.mark.parametrize("rid", ROBOTS)
@pytest.mark.parametrize("n", [2, 7])
def test_a_line_is_planned_and_executed_within_the_bound_on_time_and_within_limits(server, rid, n):
    model = _model(server, rid)
    home = server.cell.robot(rid).config.home
    home_pose = model.pose_list(np.asarray(home, dtype=float))
    A, wps = _line(home_pose, n)
    start = [*A, *home_pose[3:]]

    # joint mode first: the same path, for the deviation it had and the robot's tracking error
    _to_rest_at(server, rid, start)
    ans_j, tr_j = _run(server, rid, {"waypoints": wps})
    assert "path" not in ans_j
    joint_dev = _planned_deviation(model, tr_j, ans_j, wps, start)
    tracking = _tracking(model, tr_j)

    _to_rest_at(server, rid, start)
    body = {"waypoints": wps, "path": {"mode": "linear", "max_deviation": BOUND}}
    ans, tr = _run(server, rid, body)
    path = ans["path"]
    assert path["mode"] == "linear" and path["inserted_waypoints"] > 0
    assert path["deviation"] <= BOUND and path["rotation"] <= path["max_rotation"]
    assert path["bounded_from"] == ans["start_time"]  # at rest: from the switch tick on
    assert len(ans["joint_waypoints"]) == n and len(ans["plan"]["durations"]) == n
    np.testing.assert_allclose(ans["plan"]["durations"], [w["duration"] for w in wps], atol=1e-9)

    planned = _planned_deviation(model, tr, ans, wps, start)
    assert planned <= BOUND, f"{rid}: planned TCP {planned * 1e3:.3f} mm from the line"
    assert planned < joint_dev or joint_dev <= BOUND
    executed = _executed_deviation(model, tr, wps, start)
    print(
        f"\n{rid} n={n}: joint planned {joint_dev * 1e3:.3f} mm, tracking {tracking * 1e3:.3f} mm; linear "
        f"planned {planned * 1e3:.4f} mm, executed {executed * 1e3:.3f} mm, "
        f"{path['inserted_waypoints']} inserted"
    )
    assert executed <= BOUND + tracking, (executed, tracking)

    # on time: at each waypoint's time the reference TCP is at its pose
    times = ans["start_time"] + np.cumsum([w["duration"] for w in wps])
    P, R = _tcp(model, tr["q_ref"][rows_at(tr, times)])
    for k, w in enumerate(wps):
        np.testing.assert_allclose(P[k], w["pose"][:3], atol=1e-5)
        R_w = rpy_to_matrix(*w["pose"][3:])
        assert np.linalg.norm(pin.log3(R_w.T @ R[k])) < 1e-4
    _assert_limits(server, rid, tr)


@pytest.mark.parametrize("rid", ROBOTS)
def test_the_planned_trajectory_keeps_the_bound_and_the_limits_between_the_ticks(server, rid):
    """The service's own trajectory, sampled 10 times per tick: FK within the bound (the daemon
    checks ticks and half ticks), velocities and accelerations within their limits (the planner
    bounds them between ticks)."""
    svc = server.cell.robot(rid)
    model = _model(server, rid)
    home_pose = model.pose_list(np.asarray(svc.config.home, dtype=float))
    A, wps = _line(home_pose, 7)
    _to_rest_at(server, rid, [*A, *home_pose[3:]])
    args = [(w["pose"], w["duration"]) for w in wps]
    r = svc.executor.submit(svc.move_cartesian, args, "reject", path={"mode": "linear"}).result()
    traj = r.solution.trajectory
    ts = np.linspace(traj.start_time, traj.end_time, round(traj.duration * svc.config.control_hz) * 10 + 1)
    S = traj.sample(ts)
    P, _ = _tcp(model, S[:, 0])
    ends = traj.start_time + np.cumsum([w["duration"] for w in wps])
    pts = [A] + [np.asarray(w["pose"][:3]) for w in wps]
    seg = np.minimum(np.searchsorted(ends, ts - 1e-9), len(wps) - 1)
    dev = max(float(_segment_distance(P[seg == i], pts[i], pts[i + 1]).max()) for i in range(len(wps)))
    assert dev <= BOUND
    lim = svc.config.limits
    assert (np.abs(S[:, 1]) <= np.asarray(lim.v_max) * (1 + 1e-6)).all()
    assert (np.abs(S[:, 2]) <= np.asarray(lim.a_max) * (1 + 1e-6)).all()
    server.advance(traj.duration + 0.2)


def _start_motion(server, rid: str) -> dict:
    """A 2 s joint-space move away from home, advanced 0.3 s: the motion that must stay untouched."""
    model = _model(server, rid)
    home_pose = model.pose_list(np.asarray(server.cell.robot(rid).config.home, dtype=float))
    _to_rest_at(server, rid, home_pose)
    target = [home_pose[0], home_pose[1] + 0.05, home_pose[2] - 0.05, *home_pose[3:]]
    ans = _move(server, rid, {"waypoints": [{"pose": target, "duration": 2.0}]})
    server.advance(0.3)
    return ans


def _assert_untouched(server, rid: str, first: dict) -> None:
    mid = first["motion_id"]
    assert server.ok("GET", f"/v1/robots/{rid}/motions/{mid}")["status"] == "active"
    server.advance(first["start_time"] + first["duration"] - server.now() + 0.1)
    assert server.ok("GET", f"/v1/robots/{rid}/motions/{mid}")["status"] == "succeeded"
    np.testing.assert_allclose(server.state(rid)["q_ref"], first["joint_waypoints"][-1], atol=1e-12)


def _refused(server, rid: str, wps: list[dict]) -> dict:
    r = server.post(f"/v1/robots/{rid}/rt-move-cartesian", {"waypoints": wps, "path": {"mode": "linear"}})
    assert r.status_code == 422, r.text
    return r.json()["error"]


@pytest.mark.parametrize("rid", ROBOTS)
def test_a_segment_out_of_reach_is_refused_naming_segment_and_fraction_and_the_motion_runs_on(server, rid):
    first = _start_motion(server, rid)
    h = _model(server, rid).pose_list(np.asarray(server.cell.robot(rid).config.home, dtype=float))
    # waypoint 1 lies 0.9 m further out along base x: inside the workspace box, beyond the reach
    far = [h[0] + 0.9, h[1], h[2], *h[3:]] if rid != "lite6" else [h[0] + 0.35, h[1], h[2], *h[3:]]
    err = _refused(server, rid, [{"pose": h, "duration": 1.0}, {"pose": far, "duration": 2.0}])
    assert err["code"] == "unreachable", err
    d = err["details"]
    assert d["segment"] == 1 and 0.0 < d["fraction"] < 1.0, d
    assert "segment 1" in err["message"] and "fraction" in err["message"]
    _assert_untouched(server, rid, first)


@pytest.mark.parametrize("rid", ["lite6", "ur5"])
def test_a_segment_through_the_shoulder_singularity_is_refused_and_the_motion_runs_on(server, rid):
    """From the home pose to its mirror through the base axis, orientation kept: on the way the TCP
    crosses the axis of joint 1 (the shoulder singularity of these 6-axis arms)."""
    first = _start_motion(server, rid)
    h = _model(server, rid).pose_list(np.asarray(server.cell.robot(rid).config.home, dtype=float))
    mirror = [-h[0], -h[1], h[2], *h[3:]]
    err = _refused(server, rid, [{"pose": h, "duration": 1.0}, {"pose": mirror, "duration": 3.0}])
    assert err["code"] == "unreachable", err
    d = err["details"]
    assert d["segment"] == 1 and 0.2 < d["fraction"] < 0.8, d
    _assert_untouched(server, rid, first)


def test_the_default_mode_answers_and_moves_as_before(server):
    model = _model(server, "fr3")
    home_pose = model.pose_list(np.asarray(server.cell.robot("fr3").config.home, dtype=float))
    A, wps = _line(home_pose, 7)
    answers, traces = [], []
    for path in (None, {"mode": "joint"}, {"mode": "joint", "max_deviation": 0.001}):
        _to_rest_at(server, "fr3", [*A, *home_pose[3:]])
        body = {"waypoints": wps} if path is None else {"waypoints": wps, "path": path}
        ans, tr = _run(server, "fr3", body)
        assert set(ans) == {"motion_id", "start_time", "duration", "joint_waypoints", "timing", "plan"}
        answers.append(ans)
        traces.append(tr)
    for ans, tr in zip(answers[1:], traces[1:], strict=True):
        np.testing.assert_allclose(ans["joint_waypoints"], answers[0]["joint_waypoints"], atol=1e-9)
        assert ans["plan"] == answers[0]["plan"]
        np.testing.assert_allclose(tr["q_ref"], traces[0]["q_ref"], atol=1e-9)


@pytest.mark.parametrize(
    ("path", "field"),
    [
        ({"mode": "straight"}, "path.mode"),
        ({"mode": "linear", "max_deviation": 0}, "path.max_deviation"),
        ({"mode": "linear", "max_deviation": -0.001}, "path.max_deviation"),
        ({"mode": "linear", "max_deviation": "0.5"}, "path.max_deviation"),
        ({"mode": "linear", "max_deviation": True}, "path.max_deviation"),
        ({"mode": "linear", "max_deviation": 2.0}, "path.max_deviation"),
        ({"mode": "linear", "max_rotation": 4.0}, "path.max_rotation"),
        ({"mode": "linear", "max_rotation": 0}, "path.max_rotation"),
        ({"mode": "linear", "tolerance": 0.001}, "path.tolerance"),
        ([], "path"),
        ("linear", "path"),
    ],
)
def test_a_bad_path_is_a_422_naming_the_field_and_changes_nothing(server, path, field):
    before = server.state("fr3")
    h = before["pose"]
    r = server.post(
        "/v1/robots/fr3/rt-move-cartesian", {"waypoints": [{"pose": h, "duration": 1.0}], "path": path}
    )
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_request" and err["details"]["field"] == field, err
    assert err["message"].startswith(field)
    after = server.state("fr3")
    assert after["q_ref"] == before["q_ref"] and after["motion"] == before["motion"]


def test_a_bad_path_over_the_websocket_names_the_field(server):
    h = server.state("fr3")["pose"]
    with connect(server.ws_url) as ws:
        payload = {
            "waypoints": [{"pose": h, "duration": 1.0}],
            "path": {"mode": "linear", "max_rotation": -1},
        }
        ws.send(json.dumps({"id": 1, "robot_id": "fr3", "type": "rt-move-cartesian", "payload": payload}))
        reply = json.loads(ws.recv(timeout=30))
    assert reply["ok"] is False and reply["error"]["details"]["field"] == "path.max_rotation", reply


def test_the_service_checks_path_options_too():
    from wosplan.errors import ValidationError
    from wosplan.service.linear import PathOptions

    assert PathOptions.parse(None) == PathOptions()
    assert PathOptions.parse({"mode": "linear"}).max_deviation == 0.0005
    for bad, field in (({"mode": 3}, "path.mode"), ({"max_rotation": float("nan")}, "path.max_rotation")):
        with pytest.raises(ValidationError) as exc:
            PathOptions.parse(bad)
        assert exc.value.details["field"] == field


@pytest.mark.parametrize("rid", ["fr3", "ur5"])
def test_from_a_moving_start_the_bound_holds_from_the_first_waypoint_on(server, rid):
    model = _model(server, rid)
    home_pose = model.pose_list(np.asarray(server.cell.robot(rid).config.home, dtype=float))
    _, wps = _line(home_pose, 7)
    wps[0]["duration"] = 0.8  # the blend from the moving arm to the line's start
    first = _start_motion(server, rid)
    assert server.ok("GET", f"/v1/robots/{rid}/motions/{first['motion_id']}")["status"] == "active"
    ans, tr = _run(server, rid, {"waypoints": wps, "path": {"mode": "linear"}})
    path = ans["path"]
    assert path["bounded_from"] == pytest.approx(ans["start_time"] + 0.8, abs=1e-9)
    assert path["deviation"] <= BOUND
    on_line = tr["t"] >= path["bounded_from"] - 1e-9
    sub = {k: v[on_line] for k, v in tr.items()}
    shifted = dict(ans, start_time=path["bounded_from"])
    assert _planned_deviation(model, sub, shifted, wps[1:], wps[0]["pose"]) <= BOUND
    _assert_limits(server, rid, tr)
