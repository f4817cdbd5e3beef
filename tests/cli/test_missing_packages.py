"""A board where pybullet (or httpx) is missing or broken: ``wosplan bench qp`` and ``wosplan
robots`` still run, and the commands that need the package name it in one line, exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

# Runs each `wosplan ARGS` of a JSON list in one interpreter with MODULES made unimportable (None
# in sys.modules: ModuleNotFoundError, as when the package is not installed); prints one JSON line
# per command: its exit code, what it wrote, and whether pybullet / the server's app got loaded.
_RUN = """
import contextlib, io, json, sys
for m in sys.argv[1].split(","):
    if m:
        sys.modules[m] = None
from wosplan.cli.main import main
for args in json.loads(sys.argv[2]):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            code = main(args)
        except SystemExit as exc:
            code = exc.code
    loaded = [m for m in ("pybullet", "fastapi", "wosplan.server.app") if sys.modules.get(m) is not None]
    print(json.dumps({"code": code, "out": out.getvalue(), "loaded": loaded}))
"""


def wosplan(*commands: list[str], without: str = "", env: dict[str, str] | None = None) -> list[dict]:
    p = subprocess.run(
        [sys.executable, "-c", _RUN, without, json.dumps(commands)],
        capture_output=True,
        text=True,
        timeout=180,
        env=env,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return [json.loads(line) for line in p.stdout.splitlines()]


def test_without_pybullet_bench_qp_runs_and_the_daemon_commands_name_it() -> None:
    qp, robots, serve, e2e, soak = wosplan(
        ["bench", "qp", "--samples", "3", "--ruckig-samples", "0", "--binding-samples", "0"],
        ["robots"],
        ["serve", "--port", "0"],
        ["bench", "e2e", "--quick"],
        ["bench", "soak"],
        without="pybullet,pybullet_data",
    )
    assert qp["code"] == 0, qp["out"]
    assert qp["loaded"] == [] and robots["loaded"] == []  # import wosplan.bench.qp loads no pybullet
    assert robots["code"] == 0 and "ur5" in robots["out"], robots["out"]
    for command, r in (("serve", serve), ("bench e2e", e2e), ("bench soak", soak)):
        assert r["code"] == 2, r["out"]
        assert f"wosplan {command} needs pybullet" in r["out"] and "pip install pybullet" in r["out"]
        assert "Traceback" not in r["out"]
    assert serve["loaded"] == []  # refused before the daemon was built


def test_a_broken_pybullet_is_named_with_its_error(tmp_path: Path) -> None:
    """Installed but its compiled module does not load (here: a stand-in package that fails as a
    missing system library would)."""
    pkg = tmp_path / "pybullet"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(
        "raise ImportError('libGL.so.1: cannot open shared object file', name='pybullet')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    serve, robots = wosplan(["serve", "--port", "0"], ["robots"], env=env)
    assert serve["code"] == 2 and "wosplan serve needs pybullet" in serve["out"], serve["out"]
    assert "libGL.so.1" in serve["out"]
    assert robots["code"] == 0, robots["out"]


def test_a_bench_whose_client_package_is_missing_names_it() -> None:
    helps, soak, robots = wosplan(["bench", "--help"], ["bench", "soak", "--seconds", "1"], ["robots"],
                                  without="httpx")
    assert helps["code"] == 0 and "needs httpx" in helps["out"], helps["out"]  # listed, not hidden
    assert soak["code"] == 2 and "wosplan bench soak needs httpx" in soak["out"], soak["out"]
    assert '.[bench]' in soak["out"]
    assert robots["code"] == 0, robots["out"]
