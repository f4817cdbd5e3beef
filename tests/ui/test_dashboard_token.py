"""The dashboard against a token-protected daemon: the shell loads, nothing robot-specific does
without the token; a wrong token gets a readable refusal, the right one a working page."""

from __future__ import annotations

import httpx
import pytest
from server_util import running_server
from ui_util import open_page

TOKEN = "dashboard-s3cret"
READY = "window.wosplanDashboard && window.wosplanDashboard.sceneReady"


@pytest.fixture(scope="module")
def daemon():
    with running_server(token=TOKEN) as served:
        yield served


def test_static_shell_is_public_and_robot_routes_need_the_token(daemon):
    with httpx.Client(base_url=daemon.url, timeout=10) as anon:
        assert anon.get("/").status_code == 307
        for path in ("/ui/", "/ui/js/app.js", "/ui/vendor/three/build/three.module.js"):
            r = anon.get(path)
            assert r.status_code == 200, path
            for word in ("lite6", "ur5", "panda"):
                assert word not in r.text, (path, word)  # the shell names no robot
        robot_paths = ["/v1/ui/scene", "/v1/ui/robots/fr3/urdf", "/v1/ui/robots/fr3/meshes/0/link0.dae"]
        for path in robot_paths:
            r = anon.get(path)
            assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized", path
            r = anon.get(path, headers={"Authorization": "Bearer nope"})
            assert r.status_code == 401, path
    scene = daemon.ok("GET", "/v1/ui/scene")
    assert [r["id"] for r in scene["robots"]] == ["fr3", "lite6", "ur5"]
    urdf = daemon.get("/v1/ui/robots/fr3/urdf").text
    assert "package://" not in urdf and 'filename="meshes/0/link0.dae"' in urdf
    assert daemon.get("/v1/ui/robots/fr3/meshes/0/link0.dae").content.startswith(b"<?xml")
    # only the files the URDF names: other names, indices and paths are not found
    for bad in ("meshes/0/link1.dae", "meshes/999/link0.dae", "meshes/0/..%2F..%2Fpanda.urdf", "meshes/-1/x"):
        r = daemon.get(f"/v1/ui/robots/fr3/{bad}")
        assert r.status_code in (404, 422) and "error" in r.json(), bad
    assert daemon.get("/v1/ui/robots/nope/urdf").json()["error"]["code"] == "unknown_robot"


def test_page_asks_for_the_token_refuses_a_wrong_one_and_works_with_the_right_one(browser, daemon):
    page, _log = open_page(browser, daemon.url + "/ui/")
    try:
        page.wait_for_selector("#token-form:not([hidden])")
        daemon_message = httpx.get(daemon.url + "/v1/robots").json()["error"]["message"]
        assert daemon_message in page.inner_text("#token-message")
        body = page.inner_text("body")
        for word in ("fr3", "lite6", "ur5"):
            assert word not in body  # nothing that /v1 protects is on the page
        assert page.locator("#main").is_hidden()

        page.fill("#token-input", "wrong-token")
        page.click("#token-submit")
        page.wait_for_function("document.querySelector('#token-message').textContent.includes('refused')")
        text = page.inner_text("#token-message")
        assert text == f"The daemon refused this token. It said: {daemon_message}"
        assert page.locator("#main").is_hidden()

        page.fill("#token-input", TOKEN)
        page.click("#token-submit")
        page.wait_for_function(READY, timeout=60_000)  # the models came with the token too
        assert page.locator("#token-form").is_hidden()
        assert set(page.evaluate("window.wosplanDashboard.robots()")) == {"fr3", "lite6", "ur5"}
        page.wait_for_function("window.wosplanDashboard.state('ur5') !== null")  # the WebSocket took it
        assert page.inner_text("#connection") == "live"
        page.wait_for_selector("#metrics tbody tr[data-robot=fr3]")  # /metrics too

        # asked once: a reload keeps the token for the session
        page.reload()
        page.wait_for_function("window.wosplanDashboard && window.wosplanDashboard.started")
        assert page.locator("#token-form").is_hidden()
    finally:
        page.close()
