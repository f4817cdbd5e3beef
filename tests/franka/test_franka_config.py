"""A libfranka cell that cannot start fails at start-up with an error naming the field (no sim)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from franka_util import REPO, write_cell

from wosplan.cli.main import main
from wosplan.config.loader import load_cell
from wosplan.drivers.libfranka.simulator import free_loopback_host
from wosplan.errors import ConfigError
from wosplan.service.cell import CellService


def test_unreachable_host_names_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    host = free_loopback_host()  # nothing listens there
    cell = write_cell(tmp_path, host)
    with pytest.raises(ConfigError) as err:
        CellService(load_cell(cell))
    assert err.value.details["field"] == "robots.franka.driver.host"
    assert host in err.value.message
    assert main(["serve", "--cell", str(cell), "--port", "1"]) == 2
    assert "robots.franka.driver.host" in capsys.readouterr().err


def test_wrong_dof_names_the_field(tmp_path: Path) -> None:
    ur5 = (REPO / "configs" / "robots" / "ur5.toml").read_text()
    ur5 = re.sub(r"(?ms)^\[driver\].*?(?=^\[)", '[driver]\nkind = "libfranka"\nhost = "127.0.0.1"\n\n', ur5)
    (tmp_path / "ur5.toml").write_text(ur5)
    (tmp_path / "cell.toml").write_text('[[robots]]\nfile = "ur5.toml"\nbase_pose = [0, 0, 0, 0, 0, 0]\n')
    with pytest.raises(ConfigError) as err:
        load_cell(tmp_path / "cell.toml")
    assert err.value.details["field"] == "robots.ur5.joint_names", err.value.details
    assert "7 joints" in err.value.message


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        ({r'(?m)^realtime = ".*"$': 'realtime = "sometimes"'}, "robots.franka.driver.realtime"),
        ({r'(?m)^host = ".*"\n': ""}, "robots.franka.driver.host"),
        (
            {r"(?m)^joint_names = \[\"fr3_joint1\".*$": 'joint_names = ["a", "b"]'},
            "robots.franka.driver.joint_names",
        ),
    ],
)
def test_bad_driver_options_name_the_field(tmp_path: Path, edit: dict[str, str], field: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_cell(write_cell(tmp_path, "127.0.0.1", edit=edit))
    assert err.value.details["field"] == field, err.value.details


def test_without_the_extra_the_error_names_it(tmp_path: Path) -> None:
    # a pylibfranka that cannot be imported, ahead of the installed one
    blocked = tmp_path / "blocked" / "pylibfranka"
    blocked.mkdir(parents=True)
    (blocked / "__init__.py").write_text('raise ImportError("No module named pylibfranka")\n')
    cell = write_cell(tmp_path, "127.0.0.1")
    proc = subprocess.run(
        [sys.executable, "-m", "wosplan.cli.main", "serve", "--cell", str(cell), "--port", "1"],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(blocked.parent), "PATH": "/usr/bin:/bin"},
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert "wosplan[franka]" in proc.stderr, proc.stderr
    assert "pylibfranka is not installed" in proc.stderr and "Traceback" not in proc.stderr
