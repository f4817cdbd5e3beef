"""Driver families: a family the test registers itself serves moves through the real HTTP server,
beside pybullet arms, without any change to dispatch, service or server code."""

from __future__ import annotations

import re
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from support.memory_driver import MemoryFamily, RealtimeOnlyFamily

from wosplan.config import load_cell, robots_dir
from wosplan.errors import ConfigError
from wosplan.runtime import (
    CellRuntime,
    family_for_kind,
    rediscover_families,
    register_family,
    registered_kinds,
    unregister_family,
)
from wosplan.server.app import create_app
from wosplan.server.config import ServerSettings
from wosplan.server.run import serve_in_thread
from wosplan.service.cell import CellService

FR3_TEXT = (robots_dir() / "fr3.toml").read_text()


@pytest.fixture
def memory() -> Iterator[MemoryFamily]:
    fam = register_family(MemoryFamily())
    rt = register_family(RealtimeOnlyFamily())
    yield fam
    unregister_family(fam.name)
    unregister_family(rt.name)


def memory_robot(
    folder: Path, kind: str = "memory", options: str = "lag_ticks = 1", rid: str = "mem"
) -> Path:
    """fr3.toml as robot ``rid`` whose ``[driver]`` is ``kind`` with ``options``."""
    text = re.sub(r'^id = "fr3"', f'id = "{rid}"', FR3_TEXT, count=1, flags=re.MULTILINE)
    text, n = re.subn(r"^\[driver\]\n(.*\n)*?\n", f'[driver]\nkind = "{kind}"\n{options}\n\n', text,
                      count=1, flags=re.MULTILINE)
    assert n == 1
    path = folder / f"{rid}.toml"
    path.write_text(text)
    return path


def cell_file(folder: Path, *robots: str) -> Path:
    lines = ["physics_dt = 0.001"]
    for i, r in enumerate(robots):
        lines += ["[[robots]]", f'file = "{r}"', f"base_pose = [0.0, {1.5 * i}, 0.0, 0.0, 0.0, 0.0]"]
    path = folder / "cell.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_move_is_served_through_a_family_the_test_registered(memory, tmp_path):
    cell_cfg = load_cell(cell_file(tmp_path, str(memory_robot(tmp_path)), "lite6.toml"))
    assert cell_cfg.robot("mem").driver.options == {"lag_ticks": 1}
    cell = CellService(cell_cfg, clock_mode="lockstep")
    app = create_app(cell, owns_cell=True, start_paused=True)
    try:
        with serve_in_thread(app, ServerSettings(log_level="warning")) as srv, httpx.Client(
            base_url=srv.url, timeout=30
        ) as client:
            (group,) = memory.groups
            assert [r.id for r in group.context.robots] == ["mem"]  # lite6 went to pybullet
            home = np.array(cell_cfg.robot("mem").home)
            target = home + np.array([0.3, -0.2, 0.1, 0.2, 0.0, 0.1, -0.2])
            r = client.post("/v1/robots/mem/rt-move-joint",
                            json={"waypoints": [{"q": target.tolist(), "duration": 1.0}]})
            assert r.status_code == 200, r.text
            motion = r.json()["motion_id"]
            assert client.post("/v1/sim/advance", json={"seconds": 1.5}).status_code == 200
            assert client.get(f"/v1/robots/mem/motions/{motion}").json()["status"] == "succeeded"
            st = client.get("/v1/robots/mem/state").json()
            assert np.allclose(st["q"], target, atol=1e-9)  # the ideal arm is where it was sent
            tr = client.get("/v1/robots/mem/trace?last=60").json()
            q, q_ref = np.array(tr["q"]), np.array(tr["q_ref"])
            assert np.allclose(q[1:], q_ref[:-1], atol=1e-12)  # lag_ticks = 1 reached the driver
            assert group.steps >= 1500 and group.drivers["mem"].writes >= 150  # runner stepped it
            # the family's gripper behind the same /gripper contract
            g = client.post("/v1/robots/mem/gripper", json={"action": "close", "width": 0.02})
            assert g.status_code == 200 and g.json()["width"] == pytest.approx(0.02)
            # the pybullet robot of the same cell still serves
            assert client.get("/v1/robots/lite6/state").status_code == 200
    finally:
        cell.stop()
    assert group.calls == ["stop", "close"] and group.drivers["mem"].closed


def test_a_family_only_cell_runs_without_a_simulator(memory, tmp_path):
    cfg = load_cell(cell_file(tmp_path, str(memory_robot(tmp_path, options=""))))
    with CellRuntime(cfg, clock_mode="lockstep") as rt:
        assert rt.world is None and rt.sim is None and list(rt.groups) == ["memory"]
        rt.start(paused=True)
        assert rt.runner.advance(0.25) == pytest.approx(0.25)
        assert memory.groups[0].steps == 250
    with CellRuntime(cfg, clock_mode="realtime", switch_interval=None) as rt:
        rt.start()
    assert memory.groups[1].calls == ["start", "stop", "close"]


def test_family_options_are_validated_by_the_family_naming_the_field(memory, tmp_path):
    with pytest.raises(ConfigError) as ei:
        load_cell(cell_file(tmp_path, str(memory_robot(tmp_path, options="lag_ticks = -1"))))
    assert ei.value.details["field"] == "robots.mem.driver.lag_ticks" and ">= 0" in ei.value.message
    with pytest.raises(ConfigError) as ei:
        load_cell(cell_file(tmp_path, str(memory_robot(tmp_path, options='host = "10.0.0.2"'))))
    assert ei.value.details["field"] == "robots.mem.driver.host" and "unknown key" in ei.value.message


def test_an_unknown_kind_names_the_registered_kinds_and_a_known_plugin_its_extra(memory, tmp_path):
    with pytest.raises(ConfigError) as ei:
        load_cell(cell_file(tmp_path, str(memory_robot(tmp_path, kind="servo", options=""))))
    err = ei.value
    assert err.details["field"] == "robots.mem.driver.kind"
    assert {"memory", "position", "torque", "velocity"} <= set(err.details["kinds"])
    assert "'memory'" in err.message and "'position'" in err.message
    if "libfranka" not in registered_kinds():
        with pytest.raises(ConfigError) as ei:
            family_for_kind("libfranka")
        assert "wosplan[franka]" in ei.value.message


def test_a_realtime_only_family_refuses_the_lockstep_clock_clearly(memory, tmp_path):
    cfg = load_cell(cell_file(tmp_path, str(memory_robot(tmp_path, kind="memory-rt", options=""))))
    with pytest.raises(ConfigError) as ei:
        CellService(cfg, clock_mode="lockstep")
    assert ei.value.details["field"] == "robots.mem.driver.kind"
    assert "lockstep" in ei.value.message and "realtime" in ei.value.message
    with CellRuntime(cfg, clock_mode="realtime", switch_interval=None) as rt:  # real time is fine
        assert list(rt.drivers) == ["mem"]


def test_a_family_registered_by_an_entry_point_plugs_in(tmp_path, monkeypatch):
    """A third-party distribution on sys.path whose metadata names an entry point."""
    dist = tmp_path / "memplug-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: memplug\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[wosplan.driver_families]\nmemory-ep = memplug_family:Family\n")
    (tmp_path / "memplug_family.py").write_text(textwrap.dedent('''
        from support.memory_driver import MemoryFamily

        class Family(MemoryFamily):
            name = "memory-ep"
            kinds = ("memory-ep",)
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        rediscover_families()
        assert registered_kinds()["memory-ep"] == "memory-ep"
        cfg = load_cell(cell_file(tmp_path, str(memory_robot(tmp_path, kind="memory-ep", options=""))))
        with CellRuntime(cfg, clock_mode="lockstep") as rt:
            assert type(rt.groups["memory-ep"]).__name__ == "MemoryGroup"
    finally:
        unregister_family("memory-ep")
        sys.modules.pop("memplug_family", None)
