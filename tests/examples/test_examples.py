"""The examples of ``examples/`` in their reduced CI form (``--quick``, embedded lockstep daemon):
each runs in-process through its ``main([...])``, prints its numbers as one JSON object on the last
line, writes its PNGs, and its numbers are checked against the bounds the examples promise."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def load(name: str) -> ModuleType:
    """Import ``examples/<name>.py`` as a module (the examples folder goes on sys.path for its helpers)."""
    if str(EXAMPLES) not in sys.path:
        sys.path.insert(0, str(EXAMPLES))
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def run(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], *extra: str
) -> tuple[int, dict[str, Any]]:
    """Run an example's ``main`` in CI form; its exit code and its JSON results (the last line)."""
    code = load(name).main(["--quick", "--json", "--out", str(tmp_path), *extra])
    out = capsys.readouterr().out.strip().splitlines()
    return code, json.loads(out[-1])


def pngs(folder: Path) -> list[Path]:
    files = sorted(folder.glob("*.png"))
    assert files, f"no PNG written to {folder}"
    for f in files:
        assert f.stat().st_size > 5_000, f"{f.name} looks empty"
    return files


def test_draw_shapes(tmp_path, capsys):
    (tmp_path / "lite6_paths.png").write_bytes(b"\x89PNG" + bytes(6000))  # an earlier run's
    code, res = run("draw_shapes", tmp_path, capsys)
    assert code == 0, res["failed_checks"]
    assert res["ok"] is True
    assert res["fr3_line_planned_dev_mm"] <= 1.0  # the required bound
    # waypoints lie on the circle; the chords between them fall inside it by the sagitta
    # r (1 - cos(pi / N)) = 1.22 mm; joint-space interpolation may bend the path about as much again
    sagitta_mm = 1e3 * 0.08 * (1 - math.cos(math.pi / 18))
    assert res["sagitta_mm"] == pytest.approx(sagitta_mm, abs=1e-3)
    assert res["fr3_circle_planned_dev_mm"] <= 1.5 * sagitta_mm
    assert res["fr3_line_executed_dev_mm"] <= 5.0 and res["fr3_circle_executed_dev_mm"] <= 5.0
    assert {p.name for p in pngs(tmp_path)} >= {"fr3_paths.png", "fr3_joint.png"}
    assert res["figures"] == ["fr3_joint.png", "fr3_paths.png"]  # this run's only


def test_dynamic_grasp(tmp_path, capsys):
    code, res = run("dynamic_grasp", tmp_path, capsys)
    assert code == 0, res["failed_checks"]
    assert res["grasped"] is True  # the required bound
    assert res["lifted_m"] >= 0.10  # and the cube really came home in the hand
    assert 0.0 < res["stop_to_grasp_s"] <= 6.0
    assert res["plans"] >= 5  # it tracked: several preempting single-waypoint moves before the grasp
    assert [p.name for p in pngs(tmp_path)] == ["grasp_x.png"]


def test_dynamic_grasp_refuses_an_external_daemon(capsys):
    assert load("dynamic_grasp").main(["--url", "http://127.0.0.1:9"]) == 2
    assert "--embedded" in capsys.readouterr().err


def test_teleop(tmp_path, capsys):
    code, res = run("teleop", tmp_path, capsys, "--timestamps")
    assert code == 0, res["failed_checks"]
    for prefix in ("", "ts_"):  # the duration form (the contract) and the timestamped extension
        assert res[f"{prefix}errors"] == 0
        assert 150.0 <= res[f"{prefix}delay_ms"] <= 300.0  # the required bound (the paper: about 200 ms)
        assert res[f"{prefix}rms_error_after_delay_mm"] <= 5.0
        assert res[f"{prefix}max_accel_step_rad_s2"] <= 1.05 * res[f"{prefix}accel_step_bound_rad_s2"]
        assert res[f"{prefix}follower_requests"] >= 0.45 * res[f"{prefix}leader_requests"]  # 25 vs 50 Hz
    assert res["ts_delay_ms"] == pytest.approx(200.0, abs=15.0)  # the client's own 0.2 s offset
    names = {p.name for p in pngs(tmp_path)}
    assert names == {"teleop_joint.png", "teleop_paths.png", "teleop_ts_joint.png", "teleop_ts_paths.png"}


# Runs the example as `python examples/NAME.py --help` would, with MODULE unimportable (None in
# sys.modules makes `import MODULE` raise ModuleNotFoundError, as after `pip install -e .`).
_WITHOUT = (
    "import runpy, sys; sys.modules[sys.argv[1]] = None; path = sys.argv[2]; "
    "sys.argv = [path, '--help']; runpy.run_path(path, run_name='__main__')"
)


@pytest.mark.parametrize(
    ("name", "module"),
    [("draw_shapes", "matplotlib"), ("dynamic_grasp", "matplotlib"), ("teleop", "matplotlib"),
     ("teleop", "httpx")],
)
def test_an_example_without_its_extra_names_it_and_exits_2(name: str, module: str) -> None:
    out = subprocess.run(
        [sys.executable, "-c", _WITHOUT, module, str(EXAMPLES / f"{name}.py")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert f"{name}.py needs {module}" in out.stderr and 'pip install -e ".[examples]"' in out.stderr
    assert "Traceback" not in out.stderr and not out.stdout  # no usage text: it stopped first
