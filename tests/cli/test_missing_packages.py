"""A board where pybullet (or httpx) is missing or broken: ``wosplan bench qp`` and ``wosplan
robots`` still run, and the commands that need the package name it in one line, exit code 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

# `wosplan ARGS` with MODULES made unimportable (None in sys.modules: ModuleNotFoundError, as when
# the package is not installed), then the modules it loaded, one per line after a marker.
_RUN = """
import sys
for m in sys.argv[1].split(","):
    if m:
        sys.modules[m] = None
from wosplan.cli.main import main
try:
    code = main(sys.argv[2:])
finally:
    print("--modules--")
    print("\\n".join(sorted(m for m in sys.modules if sys.modules[m] is not None)))
sys.exit(code)
"""


def wosplan(*args: str, without: str = "", env: dict[str, str] | None = None) -> tuple[int, str, set[str]]:
    p = subprocess.run(
        [sys.executable, "-c", _RUN, without, *args], capture_output=True, text=True, timeout=120, env=env
    )
    out, _, mods = p.stdout.partition("--modules--\n")
    return p.returncode, p.stderr + out, set(mods.split())


def test_bench_qp_and_robots_run_without_pybullet() -> None:
    code, out, mods = wosplan(
        "bench", "qp", "--samples", "3", "--ruckig-samples", "0", "--binding-samples", "0",
        without="pybullet,pybullet_data",
    )
    assert code == 0, out
    assert "pybullet" not in mods and "fastapi" not in mods
    code, out, _ = wosplan("robots", without="pybullet,pybullet_data")
    assert code == 0 and "ur5" in out, out


@pytest.mark.parametrize(
    ("command", "args"),
    [("serve", ("--port", "0")), ("bench e2e", ("--quick",)), ("bench soak", ())],
)
def test_commands_that_need_pybullet_name_it(command: str, args: tuple[str, ...]) -> None:
    code, out, mods = wosplan(*command.split(), *args, without="pybullet")
    assert code == 2, out
    assert f"wosplan {command} needs pybullet" in out and "pip install pybullet" in out, out
    assert "Traceback" not in out
    assert "wosplan.server.app" not in mods  # refused before a daemon was built


def test_a_broken_pybullet_is_named_with_its_error(tmp_path: Path) -> None:
    """Installed but its compiled module does not load (here: a stand-in package that fails as a
    missing system library would)."""
    pkg = tmp_path / "pybullet"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(
        "raise ImportError('libGL.so.1: cannot open shared object file', name='pybullet')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    code, out, _ = wosplan("serve", "--port", "0", env=env)
    assert code == 2 and "wosplan serve needs pybullet" in out and "libGL.so.1" in out, out
    code, out, _ = wosplan("robots", env=env)
    assert code == 0, out


def test_a_bench_whose_client_package_is_missing_names_it() -> None:
    code, out, _ = wosplan("bench", "--help", without="httpx")
    assert code == 0 and "soak" in out and "needs httpx" in out, out  # listed, not hidden
    code, out, _ = wosplan("bench", "soak", "--seconds", "1", without="httpx")
    assert code == 2 and "wosplan bench soak needs httpx" in out and '.[bench]' in out, out
    code, out, _ = wosplan("robots", without="httpx")
    assert code == 0, out
