"""Smoke test of the daemon: a real uvicorn server, the main routes, a move paced by the sim clock."""

from __future__ import annotations

import re

import pytest
from server_util import assert_continuous, limits_of


def test_healthz_robots_state_move(server):
    assert server.ok("GET", "/healthz") == {"status": "ok"}
    robots = server.ok("GET", "/v1/robots")["robots"]
    assert [r["id"] for r in robots] == ["fr3", "lite6", "ur5"]
    assert {"id", "model", "dof", "joint_names", "control_hz", "driver", "ee_frame"} <= set(robots[0])
    st = server.state("fr3")
    assert {"time", "q", "qd", "qdd", "q_ref", "qd_ref", "qdd_ref", "pose", "motion", "fault"} <= set(st)
    assert len(st["pose"]) == 6 and len(st["q"]) == 7
    t0 = server.now()
    target = [st["pose"][0], st["pose"][1] + 0.02, st["pose"][2], *st["pose"][3:]]
    ans = server.ok(
        "POST", "/v1/robots/fr3/rt-move-cartesian", {"waypoints": [{"pose": target, "duration": 0.5}]}
    )
    assert ans["start_time"] >= t0 and ans["duration"] == 0.5
    assert {"motion_id", "start_time", "duration", "joint_waypoints", "timing"} <= set(ans)
    assert server.ok("GET", f"/v1/robots/fr3/motions/{ans['motion_id']}")["status"] == "active"
    server.advance(0.8)
    rec = server.ok("GET", f"/v1/robots/fr3/motions/{ans['motion_id']}")
    assert rec["status"] == "succeeded"
    st2 = server.state("fr3")
    assert abs(st2["pose"][1] - target[1]) < 1e-3
    assert st2["motion"] == {"id": ans["motion_id"], "status": "succeeded"}


def test_docs_pages_load_everything_from_the_daemon(server):
    """/docs and /redoc work on a cell without internet: no URL in either page names another host,
    and every script, style, icon and schema they load is served by the daemon itself."""
    for page, engine in (("/docs", "SwaggerUIBundle("), ("/redoc", "<redoc ")):
        r = server.get(page)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        html = r.text
        assert engine in html
        external = [u for u in re.findall(r"(?:https?:)?//[^\s\"'<>]+", html) if not u.startswith(server.url)]
        assert not external, (page, external)
        loads = re.findall(r"""(?:src|href|spec-url)=["']([^"']+)["']""", html)
        loads += re.findall(r"""\burl: ?["']([^"']+)["']""", html)
        assert len(loads) >= 3, (page, loads)  # script, favicon and the schema at least
        for url in loads:
            a = server.get(url)
            assert a.status_code == 200 and a.content, (page, url, a.status_code)


def test_metrics_time_the_collectors_pauses(server):
    """Every collection while the daemon serves is timed, by generation, on /metrics."""
    import gc

    def count(gen: int) -> float:
        text = server.get("/metrics").text
        line = f'wosplan_gc_pause_seconds_count{{generation="{gen}"}} '
        return float(next(ln for ln in text.splitlines() if ln.startswith(line)).split()[1])

    before = count(2)
    gc.collect()  # (the test shares the daemon's process, and so its collector)
    gc.collect()
    assert count(2) >= before + 2  # (and any the process ran meanwhile)
    text = server.get("/metrics").text
    assert "# TYPE wosplan_gc_pause_seconds histogram" in text
    assert 'wosplan_gc_pause_seconds_bucket{generation="0",le="+Inf"}' in text
    assert any(ln.startswith("wosplan_gc_frozen_objects ") for ln in text.splitlines())


def test_metrics_count_the_physics_steps(server):
    """The simulator's steps are on /metrics, one per physics_dt the clock advances."""

    def counters() -> dict[str, float]:
        out = {}
        for ln in server.get("/metrics").text.splitlines():
            for name in ("wosplan_physics_steps_total", "wosplan_physics_missed_steps_total"):
                if ln.startswith(name + '{family="pybullet"} '):
                    out[name] = float(ln.split()[1])
        return out

    before = counters()
    server.advance(0.25)
    after = counters()
    assert after["wosplan_physics_steps_total"] - before["wosplan_physics_steps_total"] == 250  # 1 ms steps
    assert "wosplan_physics_missed_steps_total" in after  # (only the realtime loop drops steps)


def test_reset_of_a_moving_robot_that_is_not_faulted_changes_nothing(server):
    """Reset clears faults; on a healthy moving arm a hold would stop it within one tick."""
    q = server.state("lite6")["q"]
    target = [q[0] + 0.8, *q[1:]]
    ans = server.ok("POST", "/v1/robots/lite6/rt-move-joint", {"waypoints": [{"q": target, "duration": 1.0}]})
    server.advance(0.5)
    moving = server.state("lite6")["qd_ref"][0]
    assert moving > 0.5
    assert server.ok("POST", "/v1/robots/lite6/reset") == {"robot_id": "lite6", "fault": None}
    server.advance(0.01)
    assert abs(server.state("lite6")["qd_ref"][0] - moving) < 0.1  # still moving, at its pace
    server.advance(0.8)
    assert server.ok("GET", f"/v1/robots/lite6/motions/{ans['motion_id']}")["status"] == "succeeded"
    assert abs(server.state("lite6")["q_ref"][0] - target[0]) < 1e-6


@pytest.mark.parametrize("after", [0.25, 0.5, 0.75])
def test_a_stop_mid_move_comes_to_rest_promptly_within_the_limits(server, after):
    """From a move's acceleration, cruise and deceleration phases (fr3 joint 1, 1 rad in 1.5 s):
    the stop takes about 3 |v| / a_max (the planner stretches it if a limit needs more), never
    the seconds an acceleration in progress once added, and covers little more than half of what
    the speed would in that time."""
    lim = limits_of(server.cell, "fr3")
    q = server.state("fr3")["q"]
    server.ok("POST", "/v1/robots/fr3/rt-move-joint",
              {"waypoints": [{"q": [q[0] + 1.0, *q[1:]], "duration": 1.5}]})  # fmt: skip
    server.advance(after)
    st = server.state("fr3")
    v, a = st["qd_ref"][0], st["qdd_ref"][0]
    assert v > 0.3
    stop = server.ok("POST", "/v1/robots/fr3/stop")
    assert stop["duration"] <= 3.0 * v / lim.a_max[0] + abs(a) / lim.j_max[0] + 0.12
    server.advance(stop["duration"] + 0.05)
    end = server.state("fr3")
    assert server.ok("GET", f"/v1/robots/fr3/motions/{stop['motion_id']}")["status"] == "succeeded"
    assert max(map(abs, end["qd_ref"])) < 1e-9
    assert end["q_ref"][0] - st["q_ref"][0] <= 0.6 * v * stop["duration"] + 0.01
    tr = server.trace("fr3", last=stop["duration"] + 0.3)
    assert_continuous(tr, lim, server.cell.robot("fr3").config.control_hz)


def test_a_timestamped_request_whose_times_all_passed_is_told_how_late_it_is(server):
    """Its last waypoint is planned one tick after the switch; when that breaks a limit, the error
    names the lateness, not a duration scale (which means nothing for times). Nothing changes."""
    q = server.state("lite6")["q"]
    move = {"waypoints": [{"q": [q[0] + 1.5, *q[1:]], "duration": 1.5}], "on_infeasible": "stretch"}
    ans = server.ok("POST", "/v1/robots/lite6/rt-move-joint", move)
    server.advance(0.8)
    r = server.post("/v1/robots/lite6/rt-move-joint", {"waypoints": [{"q": q, "time": 0.1}]})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "infeasible" and err["details"]["field"] == "waypoints[0].time"
    assert "before the switch tick" in err["message"] and "scaling" not in err["message"]
    assert err["details"]["late"] == pytest.approx(err["details"]["switch_time"] - 0.1)
    assert err["details"].get("min_scale") is None
    assert server.state("lite6")["motion"] == {"id": ans["motion_id"], "status": "active"}
    server.advance(1.0)
