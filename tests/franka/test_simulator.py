"""The test run's children end with it: a killed launcher (pytest, a bench) leaves neither
franka-sim nor a ``wosplan serve`` behind. And the launcher's own output."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from support.processes import ended

HERE = Path(__file__).resolve().parent

# a launcher like the fixtures: franka-sim, then a daemon for it; prints both pids, then waits
_LAUNCHER = r"""
import sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[4])
from franka_util import Daemon, write_cell
from wosplan.drivers.libfranka.simulator import FrankaSim, free_loopback_host
folder = Path(sys.argv[3])
sim = FrankaSim(Path(sys.argv[1]), Path(sys.argv[2]), free_loopback_host(), log=folder / "sim.log").start()
daemon = Daemon(write_cell(folder, sim.host), folder / "daemon.log")
print(sim.pid, daemon.proc.pid, flush=True)
time.sleep(600)
"""


def test_a_killed_launcher_leaves_no_simulator_and_no_daemon(
    franka_sim_python: Path, franka_mjcf: Path, tmp_path: Path
) -> None:
    launcher = subprocess.Popen(
        [sys.executable, "-c", _LAUNCHER, str(franka_sim_python), str(franka_mjcf), str(tmp_path), str(HERE)],
        stdout=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
    )
    pids: list[int] = []
    try:
        line = launcher.stdout.readline()
        assert line, f"the launcher ended: {launcher.wait()}"
        pids = [int(p) for p in line.split()]
        assert not any(ended(p) for p in pids)
        launcher.kill()  # SIGKILL: no handler, no atexit runs
        launcher.wait(10)
        deadline = time.monotonic() + 10
        while not all(ended(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [p for p in pids if not ended(p)] == []
    finally:
        launcher.kill()
        launcher.stdout.close()
        for p in pids:  # what the launcher left behind, by pid
            if not ended(p):
                os.kill(p, signal.SIGKILL)


def test_the_launcher_says_it_prepares_the_venv_only_when_it_does(
    franka_sim_python: Path, franka_mjcf: Path, capsys
) -> None:
    from wosplan.drivers.libfranka import simulator

    assert simulator.main(["--prepare"]) == 0  # (the fixtures prepared it: nothing to do)
    out = capsys.readouterr().out
    assert "franka-sim ready: " in out and "preparing" not in out, out
