"""The libfranka FR3 over the wire: ``wosplan serve`` drives franka-sim through pylibfranka.

Real time (an arm cannot wait for a simulated clock): the waits are generous and nothing asserts a
duration. franka-sim runs with the FCI's motion limits enforced, so a discontinuous or too fast
command would abort the motion with a reflex and fault the robot.
"""

from __future__ import annotations

import math
import time

import numpy as np
from franka_util import ROBOT, ROBOT_FILE, Daemon

from wosplan.config.loader import load_robot
from wosplan.drivers.libfranka.simulator import FrankaSim
from wosplan.kinematics.model import RobotModel

SEGMENT = 0.5  # [s] per waypoint (the paper's)
LINE_N, LINE_LENGTH = 7, 0.30
CIRCLE_N, CIRCLE_R = 18, 0.08
TOLERANCE = 0.002  # [m] the measured TCP path passes every waypoint this close

MODEL = RobotModel(load_robot(ROBOT_FILE))


def tcp(q: np.ndarray) -> np.ndarray:
    return np.array([MODEL.fk_position(row) for row in np.atleast_2d(q)])


def move(d: Daemon, waypoints: list[tuple[list[float], float]], policy: str = "reject") -> dict:
    body = {"waypoints": [{"pose": p, "duration": t} for p, t in waypoints], "on_infeasible": policy}
    return d.post(f"/robots/{ROBOT}/rt-move-cartesian", body)


def run(d: Daemon, answer: dict) -> str:
    rec = d.wait_motion(answer["motion_id"])
    st = d.wait_settled()
    assert st["fault"] is None, st["fault"]
    return rec["status"]


def draw(d: Daemon, targets: np.ndarray, rpy: list[float]) -> float:
    """Draw through ``targets``; the largest, over waypoints, distance [m] from the waypoint to the
    TCP path measured through libfranka (FK of the trace's measured q)."""
    ans = move(d, [([*p, *rpy], SEGMENT) for p in targets.tolist()])
    assert run(d, ans) == "succeeded"
    now = d.state()["time"]
    tr = d.get(f"/robots/{ROBOT}/trace", params={"last": now - ans["start_time"] + 0.2})
    q = np.array(tr["q"])[np.array(tr["t"]) >= ans["start_time"] - 1e-9]
    path = tcp(q)
    gaps = [float(np.min(np.linalg.norm(path - w, axis=1))) for w in targets]
    return max(gaps)


def test_draws_the_papers_line_and_circle_within_2_mm(daemon: Daemon) -> None:
    home = load_robot(ROBOT_FILE).home.tolist()
    ans = daemon.post(f"/robots/{ROBOT}/rt-move-joint", {"waypoints": [{"q": home, "duration": 3.0}]})
    assert run(daemon, ans) == "succeeded"
    pose0 = daemon.state()["pose"]
    c, rpy = np.array(pose0[:3]), list(pose0[3:])
    half = np.array([0.0, LINE_LENGTH / 2, 0.0])
    a, b = c - half, c + half
    assert run(daemon, move(daemon, [([*a, *rpy], 1.5)], "stretch")) == "succeeded"
    line = draw(daemon, np.array([a + (b - a) * (i / LINE_N) for i in range(1, LINE_N + 1)]), rpy)
    start = c + np.array([CIRCLE_R, 0.0, 0.0])
    assert run(daemon, move(daemon, [([*start, *rpy], 1.5)], "stretch")) == "succeeded"
    ang = 2 * math.pi * np.arange(1, CIRCLE_N + 1) / CIRCLE_N
    circle = draw(daemon, c + CIRCLE_R * np.stack([np.cos(ang), np.sin(ang), 0 * ang], axis=1), rpy)
    m = daemon.driver_metrics()
    print(
        f"\nlibfranka FR3 tracking: line {1e3 * line:.3f} mm, circle {1e3 * circle:.3f} mm (worst waypoint); "
        f"driver cycles {m['wosplan_driver_cycles_total']:.0f}, "
        f"missed {m['wosplan_driver_missed_cycles_total']:.0f}, "
        f"success rate {m['wosplan_driver_command_success_rate']}"
    )
    assert line < TOLERANCE, line
    assert circle < TOLERANCE, circle
    assert m["wosplan_driver_cycles_total"] > 1000


def test_preemption_at_1_hz_and_a_25_hz_stream_run_without_a_libfranka_error(daemon: Daemon) -> None:
    pose0 = daemon.state()["pose"]
    c, rpy = np.array(pose0[:3]), list(pose0[3:])
    ids = []
    # 1 Hz: each request preempts the previous one half-way
    for i in range(4):
        target = c + np.array([0.0, 0.06 if i % 2 == 0 else -0.06, 0.03])
        ids.append(move(daemon, [([*target, *rpy], 2.0)], "stretch")["motion_id"])
        time.sleep(1.0)
    # 25 Hz: a target ahead of the arm on a small circle, every 40 ms
    for k in range(50):
        phi = 2 * math.pi * k / 50
        target = c + np.array([0.04 * math.cos(phi) - 0.04, 0.04 * math.sin(phi), 0.0])
        ids.append(move(daemon, [([*target, *rpy], 0.3)], "stretch")["motion_id"])
        time.sleep(0.04)
    st = daemon.wait_settled()
    assert st["fault"] is None, st["fault"]
    statuses = [daemon.wait_motion(i)["status"] for i in ids]
    assert set(statuses) <= {"succeeded", "preempted"}, statuses
    assert statuses[-1] == "succeeded"
    assert statuses[:3] == ["preempted"] * 3


def test_gripper_opens_and_closes_through_libfranka(daemon: Daemon) -> None:
    opened = daemon.post(f"/robots/{ROBOT}/gripper", {"action": "open"})
    assert opened["action"] == "open" and abs(opened["width"] - 0.08) < 0.005, opened
    closed = daemon.post(f"/robots/{ROBOT}/gripper", {"action": "close", "width": 0.02, "force": 30.0})
    assert closed["width"] < opened["width"] - 0.03, closed
    assert closed["grasped"] is False  # franka-sim's hand holds nothing
    bad = daemon.post(f"/robots/{ROBOT}/gripper", {"action": "close", "width": 0.5}, status=422)
    assert bad["error"]["details"]["field"] == "width", bad
    assert daemon.state()["gripper"]["width"] == closed["width"]


def test_a_close_on_nothing_holds_nothing(daemon: Daemon) -> None:
    for close in ({"action": "close"}, {"action": "close", "width": 0.003}):  # (within 5 mm of 0)
        daemon.post(f"/robots/{ROBOT}/gripper", {"action": "open"})
        closed = daemon.post(f"/robots/{ROBOT}/gripper", close)
        assert closed["grasped"] is False, closed  # the fingers met each other, not an object
        assert daemon.state()["gripper"]["grasped"] is False


# (before the restart test below: on a hand that a restart broke, this test's first open would
# fail instead of the command after the reset it checks)
def test_after_a_restart_and_a_reset_the_hand_answers_at_once(daemon: Daemon, sim: FrankaSim) -> None:
    daemon.post(f"/robots/{ROBOT}/gripper", {"action": "open"})
    sim.kill()
    deadline = time.monotonic() + 30
    while daemon.state()["fault"] is None:  # the arm's loop notices the lost robot
        assert time.monotonic() < deadline
        time.sleep(0.1)
    sim.start()
    assert daemon.post(f"/robots/{ROBOT}/reset")["fault"] is None
    closed = daemon.post(f"/robots/{ROBOT}/gripper", {"action": "close", "width": 0.02})
    assert closed["action"] == "close" and closed["width"] < 0.03, closed
    assert daemon.state()["gripper"]["width"] == closed["width"]


def test_killed_simulator_faults_the_robot_and_reset_recovers(daemon: Daemon, sim: FrankaSim) -> None:
    pose0 = daemon.state()["pose"]
    target = [pose0[0], pose0[1] + 0.1, *pose0[2:]]
    ans = move(daemon, [(target, 4.0)], "stretch")
    time.sleep(1.0)
    sim.kill()
    rec = daemon.wait_motion(ans["motion_id"])
    assert rec["status"] == "aborted", rec
    st = daemon.state()
    assert st["fault"] is not None and "libfranka" in st["fault"], st["fault"]
    assert "libfranka" in rec["reason"]
    assert daemon.get("/robots")  # the daemon keeps serving
    refused = daemon.http.post(
        f"/robots/{ROBOT}/rt-move-cartesian", json={"waypoints": [{"pose": pose0, "duration": 1.0}]}
    )
    assert refused.status_code >= 400 and "reset" in refused.text
    sim.start()
    answer = daemon.post(f"/robots/{ROBOT}/reset")
    assert answer["fault"] is None, answer
    assert daemon.state()["fault"] is None
    assert run(daemon, move(daemon, [(pose0, 1.5)], "stretch")) == "succeeded"
