"""The repo's packaging files agree with the package: console script, Docker files, lint."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_console_script_is_declared_and_resolves() -> None:
    target = _pyproject()["project"]["scripts"]["wosplan"]
    module, func = target.split(":")
    mod = __import__(module, fromlist=[func])
    assert callable(getattr(mod, func))


def test_cli_help_works_for_the_daemon() -> None:
    for args in (["--help"], ["serve", "--help"]):
        out = subprocess.run(
            [sys.executable, "-m", "wosplan.cli.main", *args], capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        assert "usage" in out.stdout.lower()


def test_dockerfile_runs_the_console_script_on_the_default_port() -> None:
    from wosplan.server.config import ServerSettings

    text = (ROOT / "Dockerfile").read_text()
    default_port = ServerSettings.model_fields["port"].default
    assert f"EXPOSE {default_port}" in text
    cmd = next(line for line in text.splitlines() if line.startswith("CMD"))
    assert '"wosplan", "serve"' in cmd and '"0.0.0.0"' in cmd and str(default_port) in cmd
    assert "FROM python:3.11-slim" in text
    assert "WOSPLAN_TOKEN" in text  # the token comes from the environment


def test_compose_matches_the_package_and_the_app() -> None:
    from wosplan.config import load_cell
    from wosplan.server.config import ServerSettings

    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    svc = compose["services"]["wosplan"]
    port = ServerSettings.model_fields["port"].default
    assert f"{port}:{port}" in svc["ports"]
    assert svc["command"][:2] == ["wosplan", "serve"]
    assert "WOSPLAN_TOKEN" in svc["environment"]
    # the configs volume is mounted where the command's --cell points, and that cell loads
    host, target = svc["volumes"][0].split(":")[:2]
    cell_arg = svc["command"][svc["command"].index("--cell") + 1]
    assert cell_arg.startswith(target)
    cell = load_cell(ROOT / host.removeprefix("./") / Path(cell_arg).relative_to(target))
    assert {r.id for r in cell.robots} == {"fr3", "lite6", "ur5"}
    # the healthcheck asks a path the app really serves, without a token
    health = " ".join(svc["healthcheck"]["test"])
    assert f"127.0.0.1:{port}/healthz" in health


def test_healthcheck_path_exists_in_the_app() -> None:
    from wosplan.config import load_cell
    from wosplan.server.app import create_app
    from wosplan.service import CellService

    cell = CellService(load_cell(), clock_mode="lockstep")
    try:
        app = create_app(cell)
        paths = {getattr(r, "path", None) for r in app.routes}
        spec = app.openapi()["paths"]
    finally:
        cell.stop()
    assert "/healthz" in paths and "/healthz" in spec
    assert "/v1/robots/{robot_id}/rt-move-cartesian" in spec


@pytest.mark.skipif(
    shutil.which("ruff") is None and not Path(sys.executable).with_name("ruff").exists(),
    reason="ruff is in the test extra",
)
def test_ruff_check_is_clean() -> None:
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    out = subprocess.run(
        [ruff, "check", "wosplan", "tests", "examples", "benchmarks"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stdout[-3000:]
