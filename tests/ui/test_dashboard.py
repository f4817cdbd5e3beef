"""The dashboard in a real browser against a real lockstep daemon (no token).

The page is driven through its own controls (jog, advance) and checked against the daemon's API:
the motion's status, ``/trace`` for the plotted values, and the IK target for the drawn TCP path.
"""

from __future__ import annotations

import math
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from server_util import running_server
from ui_util import open_page

ROBOTS = {"fr3", "lite6", "ur5"}
READY = "window.wosplanDashboard && window.wosplanDashboard.sceneReady"


@pytest.fixture(scope="module")
def daemon():
    with running_server() as served:
        yield served


@pytest.fixture(scope="module")
def page(daemon, browser):  # daemon first: it stops after the browser
    pg, log = open_page(browser, daemon.url + "/")
    pg.wait_for_function(READY, timeout=60_000)
    pg.log = log
    yield pg
    pg.close()


def jog_and_advance(page, daemon, robot: str, direction: str, step: float, duration: float) -> dict:
    """Jog through the page's buttons, run the clock through the page; the daemon's motion record."""
    page.select_option("#robot-select", robot)
    page.fill("#jog-step", str(step))
    page.fill("#jog-duration", str(duration))
    before = page.evaluate("JSON.stringify(window.wosplanDashboard.lastMove())")
    page.click(f'[data-jog="{direction}"]')
    page.wait_for_function(
        f"JSON.stringify(window.wosplanDashboard.lastMove()) !== {before!r} "
        "&& window.wosplanDashboard.lastMove() !== null"
    )
    move = page.evaluate("window.wosplanDashboard.lastMove()")
    assert move["robot"] == robot and page.locator("#message").is_hidden(), page.inner_text("#message")
    page.fill("#advance-seconds", str(duration + 0.2))
    page.click("#advance")
    return move


def test_page_loads_without_console_errors_and_lists_the_cell(page, daemon):
    ids = set(page.locator("#robots li").evaluate_all("els => els.map(e => e.dataset.robot)"))
    assert ids == ROBOTS == {r["id"] for r in daemon.ok("GET", "/v1/robots")["robots"]}
    assert set(page.evaluate("window.wosplanDashboard.robots()")) == ROBOTS
    page.wait_for_function("['fr3','lite6','ur5'].every(r => window.wosplanDashboard.state(r))")
    assert page.inner_text("#connection") == "live"
    assert "lockstep" in page.inner_text("#clock")
    page.wait_for_selector("#metrics tbody tr[data-robot=ur5]")
    assert page.log.errors == []


def test_jog_through_the_page_succeeds_in_the_daemon_and_on_the_page(page, daemon):
    move = jog_and_advance(page, daemon, "fr3", "+z", 0.05, 0.5)
    mid = move["motion_id"]
    page.wait_for_function("window.wosplanDashboard.lastMove().status === 'succeeded'")
    rec = daemon.ok("GET", f"/v1/robots/fr3/motions/{mid}")
    assert rec["status"] == "succeeded"
    assert page.inner_text("#last-move") == f"{mid} succeeded"
    page.wait_for_function(
        "document.querySelector('#robots li[data-robot=fr3] .motion').textContent"
        f".includes('{mid} succeeded')"
    )
    assert page.log.errors == []


def test_plotted_reference_equals_trace_and_the_path_ends_at_the_target(page, daemon):
    start_pose = daemon.state("lite6")["pose"]
    move = jog_and_advance(page, daemon, "lite6", "-x", 0.04, 0.6)
    page.wait_for_function("window.wosplanDashboard.lastMove().status === 'succeeded'")
    rec = daemon.ok("GET", f"/v1/robots/lite6/motions/{move['motion_id']}")
    tr = daemon.trace("lite6", last=10)
    mid_t = rec["start_time"] + rec["duration"] / 2
    k = int(np.argmin(np.abs(tr["t"] - mid_t)))
    t_k = float(tr["t"][k])
    for joint in (1, 2):
        page.select_option("#joint-select", str(joint))
        page.wait_for_function(
            f"(d => d.robot === 'lite6' && d.joint === {joint} && d.t.some(t => Math.abs(t - {t_k}) < 1e-9))"
            "(window.wosplanDashboard.plotData())"
        )
        data = page.evaluate("window.wosplanDashboard.plotData()")
        i = int(np.argmin(np.abs(np.asarray(data["t"]) - t_k)))
        assert abs(data["t"][i] - t_k) < 1e-9
        assert abs(data["q_ref"][i] - tr["q_ref"][k, joint]) <= 1e-6
        assert abs(data["q"][i] - tr["q"][k, joint]) <= 1e-6
        assert abs(data["qd_ref"][i] - tr["qd_ref"][k, joint]) <= 1e-6
        assert abs(data["qdd_ref"][i] - tr["qdd_ref"][k, joint]) <= 1e-6
        assert abs(data["error"][i] - (tr["q_ref"][k, joint] - tr["q"][k, joint])) <= 1e-6
        assert abs(tr["qd_ref"][k, joint]) > 1e-3  # mid-motion: the compared values are not all zero
    # the drawn TCP path (the URDF's forward kinematics over the motion's q_ref, in the browser)
    # ends where the move asked for: the start pose moved 4 cm along -x of the base frame
    page.wait_for_function(
        "window.wosplanDashboard.pathPoints('lite6').length > 10", timeout=20_000
    )
    pts = np.asarray(page.evaluate("window.wosplanDashboard.pathPoints('lite6')"))
    target = np.asarray(start_pose[:3]) + np.array([-0.04, 0.0, 0.0])
    assert np.linalg.norm(pts[-1] - target) < 2e-3, (pts[-1], target)
    assert np.linalg.norm(pts[0] - np.asarray(start_pose[:3])) < 2e-3
    assert page.log.errors == []


def test_error_message_is_shown_as_the_daemon_sent_it(page, daemon):
    page.select_option("#robot-select", "ur5")
    page.fill("#jog-step", "0.2")  # 0.2 m is the step input's max; repeated, it leaves the workspace
    page.fill("#jog-duration", "0.1")
    page.click('[data-jog="+z"]')
    page.wait_for_function("!document.querySelector('#message').hidden")
    text = page.inner_text("#message")
    code, _, message = text.partition(": ")
    assert code in ("infeasible", "unreachable", "out_of_workspace"), text
    assert len(message) > 20
    # the same request over HTTP gives the same message, word for word
    st = daemon.state("ur5")
    pose = [*st["pose"]]
    pose[2] += 0.2
    r = daemon.post("/v1/robots/ur5/rt-move-cartesian", {"waypoints": [{"pose": pose, "duration": 0.1}]})
    assert r.status_code >= 400 and r.json()["error"]["message"] == message
    # the browser logs the refused request itself; nothing else went wrong
    assert all("status of 422" in e for e in page.log.errors), page.log.errors
    page.log.errors.clear()


def test_an_error_stays_until_the_users_next_action(page, daemon):
    page.select_option("#robot-select", "ur5")  # no gripper
    page.click("#gripper-close")  # (the message may still hold an earlier test's error)
    page.wait_for_function("document.querySelector('#message').textContent.startsWith('no_gripper')")
    text = page.inner_text("#message")
    assert text.startswith("no_gripper: "), text
    assert page.inner_text("#last-move") == "gripper close: refused (the message says why)"
    # two metrics polls later (every 2 s, each a success) the answer is still on the page
    page.wait_for_timeout(4500)
    assert page.locator("#message").is_visible() and page.inner_text("#message") == text
    page.select_option("#robot-select", "fr3")
    page.click("#stop")  # the next action, a success, clears it
    page.wait_for_function("document.querySelector('#message').hidden", timeout=20_000)
    assert page.inner_text("#last-move").startswith("fr3-")
    assert all("status of 409" in e for e in page.log.errors), page.log.errors
    page.log.errors.clear()


HIDE = """() => {
  for (const [k, v] of [['hidden', true], ['visibilityState', 'hidden']])
    Object.defineProperty(document, k, { configurable: true, get: () => v });
  document.dispatchEvent(new Event('visibilitychange'));
}"""
SHOW = """() => {
  delete document.hidden; delete document.visibilityState;  // the prototype's getters again
  document.dispatchEvent(new Event('visibilitychange'));
}"""


def test_a_hidden_page_draws_nothing_and_fills_the_plots_from_trace_when_shown(page, daemon):
    dash = "window.wosplanDashboard"
    page.select_option("#robot-select", "fr3")
    page.wait_for_function(f"{dash}.stateRate === 10")
    page.evaluate(HIDE)
    page.wait_for_function(f"{dash}.stateRate === 1")  # the daemon confirmed the lower rate
    frames, shown_time = page.evaluate(f"{dash}.frames()"), page.inner_text("#sim-time")
    t = daemon.advance(0.8)  # no motion: the plots' new rows come from the topic and the show
    page.wait_for_function(f"({dash}.state('fr3') || {{time: 0}}).time >= {t - 0.0101}", timeout=20_000)
    # a new state arrived (new time, new plot rows), yet nothing was drawn: no frame, text or plot
    assert page.evaluate(f"{dash}.frames()") == frames
    assert page.inner_text("#sim-time") == shown_time
    page.evaluate(SHOW)
    page.wait_for_function(f"{dash}.stateRate === 10")
    page.wait_for_function(
        f"(f => f.page > {frames['page']} && f.plots > {frames['plots']})({dash}.frames())"
    )
    page.wait_for_function(f"document.querySelector('#sim-time').textContent !== {shown_time!r}")
    # the plots hold every tick of the hidden span (from /trace, not the 1 Hz topic), exactly
    tr = daemon.trace("fr3", last=1.0)
    want = tr["t"][tr["t"] > t - 0.8]
    page.wait_for_function(
        f"(d => d.robot === 'fr3' && {list(map(float, want))}"
        f".every(t => d.t.some(x => Math.abs(x - t) < 1e-9)))({dash}.plotData())"
    )
    data = page.evaluate(f"{dash}.plotData()")
    j = data["joint"]
    i = data["t"].index(min(data["t"], key=lambda x: abs(x - want[len(want) // 2])))
    k = int(np.argmin(np.abs(tr["t"] - data["t"][i])))
    assert abs(data["q_ref"][i] - tr["q_ref"][k, j]) <= 1e-6
    assert page.log.errors == []


def test_an_idle_cell_redraws_only_the_clock_once_a_second(page, daemon):
    """Idle robots keep sending their pose (with simulation noise far below a pixel) and a new time:
    the page redraws the time text about once a second, the 3D scene not at all and the plots of
    the still robot every few seconds, instead of at its frame rate; a move draws again."""
    dash = "window.wosplanDashboard"
    page.select_option("#robot-select", "fr3")
    t = daemon.advance(1.0)  # earlier motions finished
    page.wait_for_function(f"({dash}.state('fr3') || {{time: 0}}).time >= {t - 0.0101}")
    page.wait_for_timeout(1200)  # the frames owed to the last changes are drawn
    f0, w0, n = page.evaluate(f"{dash}.frames()"), time.monotonic(), 0
    while time.monotonic() - w0 < 4.0:  # idle robots, the clock moving: new states, new rows
        t = daemon.advance(0.02)
        n += 1
        page.wait_for_timeout(50)
    page.wait_for_function(f"({dash}.state('fr3') || {{time: 0}}).time >= {t - 0.0101}")
    f1, wall = page.evaluate(f"{dash}.frames()"), time.monotonic() - w0
    assert n > 20 and f1["scene"] == f0["scene"], (f0, f1)  # nothing moved: no 3D frame
    assert 1 <= f1["page"] - f0["page"] <= wall + 2, (f0, f1, wall)  # ~1 a second, not 3
    assert f1["plots"] - f0["plots"] <= wall / 5 + 1, (f0, f1, wall)
    assert page.inner_text("#sim-time") != ""
    move = jog_and_advance(page, daemon, "fr3", "+x", 0.02, 0.3)
    page.wait_for_function(f"{dash}.lastMove().status === 'succeeded' && {dash}.sceneDrawn")
    assert move["motion_id"] and page.evaluate(f"{dash}.frames()")["scene"] > f1["scene"]
    assert page.log.errors == []


def test_a_paused_clock_draws_no_frame(page, daemon):
    """Between advances of a lockstep clock the states keep coming, each the same as the last: the
    page draws nothing until the clock moves again."""
    dash = "window.wosplanDashboard"
    t = daemon.advance(0.1)
    caught_up = f"['fr3','lite6','ur5'].every(r => ({dash}.state(r) || {{time: 0}}).time >= {t - 0.0101})"
    page.wait_for_function(caught_up)
    page.wait_for_timeout(1500)  # the frames owed to the last changes are drawn
    f0, s0 = page.evaluate(f"{dash}.frames()"), page.evaluate(f"{dash}.stats()")
    page.wait_for_timeout(2500)
    f1, s1 = page.evaluate(f"{dash}.frames()"), page.evaluate(f"{dash}.stats()")
    assert s1["wsFrames"] - s0["wsFrames"] >= 10, (s0, s1)  # states arrived all along
    assert f1 == f0, (f0, f1)
    shown = page.inner_text("#sim-time")
    t = daemon.advance(0.1)
    page.wait_for_function(f"document.querySelector('#sim-time').textContent !== {shown!r}")
    assert page.evaluate(f"{dash}.frames()")["page"] > f1["page"]
    assert page.log.errors == []


def test_a_moving_arm_is_rendered_every_other_frame_with_software_webgl(page, daemon):
    """While an arm moves, the page's frames (3 a second with software WebGL) keep the text and plots
    current, and the 3D view renders in every other one at most (1.5 a second: a render costs
    SwiftShader ~20 ms of CPU); the last pose is drawn once the arm stops."""
    dash = "window.wosplanDashboard"
    assert page.evaluate(f"{dash}.meshes()")["software"] is True
    assert page.evaluate(f"[{dash}.sceneHz, {dash}.frameHz]") == [1.5, 3]
    page.select_option("#robot-select", "fr3")
    page.fill("#jog-step", "0.05")
    page.fill("#jog-duration", "3.0")
    before = page.evaluate(f"JSON.stringify({dash}.lastMove())")
    page.click('[data-jog="-x"]')
    page.wait_for_function(f"{dash}.lastMove() !== null && JSON.stringify({dash}.lastMove()) !== {before!r}")
    f0, w0 = page.evaluate(f"{dash}.frames()"), time.monotonic()
    while time.monotonic() - w0 < 4.0:  # the arm moves all along: new poses at the state rate
        daemon.advance(0.04)
        page.wait_for_timeout(50)
    f1, wall = page.evaluate(f"{dash}.frames()"), time.monotonic() - w0
    scenes, frames = f1["scene"] - f0["scene"], f1["page"] - f0["page"]
    assert 3 <= scenes <= 1.5 * wall + 1, (f0, f1, wall)  # live, at half the frame rate
    assert frames >= scenes + 3, (f0, f1, wall)  # frames between them draw the text and plots
    daemon.advance(3.0)
    page.wait_for_function(f"{dash}.lastMove().status === 'succeeded'")
    page.wait_for_function(f"{dash}.sceneDrawn")
    assert page.log.errors == []


def test_screenshot_during_a_drawing_motion(page, daemon, tmp_path_factory):
    """A square drawn by the FR3 and a circle by the Lite 6, pictured halfway through."""
    waypoints = {}
    for robot, shape in (("fr3", "square"), ("lite6", "circle")):
        p0 = daemon.state(robot)["pose"]
        if shape == "square":
            corners = [(0, 0.2), (-0.15, 0.2), (-0.15, 0), (0, 0)]
            pts = [(p0[0] + dx, p0[1] + dy, p0[2]) for dx, dy in corners]
        else:
            pts = [
                (p0[0] + 0.08 * (math.cos(a) - 1), p0[1] + 0.08 * math.sin(a), p0[2])
                for a in np.linspace(0, 2 * math.pi, 17)[1:]
            ]
        d = 4.0 / len(pts)  # both shapes take 4 s
        waypoints[robot] = [{"pose": [*xyz, *p0[3:]], "duration": d} for xyz in pts]
        daemon.ok("POST", f"/v1/robots/{robot}/rt-move-cartesian", {"waypoints": waypoints[robot]})
    page.select_option("#robot-select", "fr3")
    # software WebGL (this headless chromium) draws the collision meshes unless asked: the picture
    # shows the detailed ones, switched on with the page's own box
    assert page.evaluate("window.wosplanDashboard.meshes()")["detailed"] is False
    page.check("#detail")
    assert page.evaluate("window.wosplanDashboard.meshes()")["detailed"] is True
    t_end = daemon.now() + 0.6 * 4.0
    while daemon.now() < t_end:  # short steps so that the state topic samples the whole path
        t = daemon.advance(0.08)
        # the state's time is that of the last tick run, one period before the clock's
        page.wait_for_function(
            f"(window.wosplanDashboard.state('lite6') || {{time: 0}}).time >= {t - 0.0101}")
    page.wait_for_function("window.wosplanDashboard.pathPoints('lite6').length > 20")
    # the scene renders on demand at a capped rate: wait until the last pose is on the canvas
    page.wait_for_function("window.wosplanDashboard.sceneDrawn")
    out = tmp_path_factory.mktemp("dashboard") / "dashboard.png"
    page.screenshot(path=str(out))
    print(f"\ndashboard screenshot: {out}")
    assert out.stat().st_size > 20_000
    copy_to = _readme_picture()
    if copy_to is not None:
        shutil.copyfile(out, copy_to)
    assert page.log.errors == []


def _readme_picture() -> Path | None:
    """Set WOSPLAN_DASHBOARD_PNG=docs/img/dashboard.png to refresh the README's picture."""
    import os

    target = os.environ.get("WOSPLAN_DASHBOARD_PNG")
    return Path(target) if target else None


def test_charts_follow_their_column_when_the_window_is_resized(browser, daemon):
    """The tracking charts fill their grid cell after a resize (narrower and wider), and once the
    layout settles nothing resizes them again (a chart that sized itself from a callback could
    widen its own column and resize forever)."""
    pg, log = open_page(browser, daemon.url + "/ui/", width=1400, height=900)
    try:
        pg.wait_for_function(READY, timeout=60_000)
        widths = "['q', 'err', 'qd', 'qdd'].map(k => [document.querySelector(`#plot-${k}`).clientWidth, " \
            "document.querySelector(`#plot-${k} .uplot`).offsetWidth])"  # fmt: skip
        start = pg.evaluate(widths)[0][0]
        seen = []
        for w in (1100, 1500):
            pg.set_viewport_size({"width": w, "height": 900})
            pg.wait_for_function(f"({widths}).every(([cell, chart]) => cell === chart)", timeout=10_000)
            first = pg.evaluate(widths)
            pg.wait_for_timeout(500)
            assert pg.evaluate(widths) == first  # settled: no resize after the layout's own
            seen.append(first[0][0])
        assert seen[0] < start < seen[1], (start, seen)  # the cells (and charts) followed the window
        assert not log.errors, log.errors
    finally:
        pg.close()
