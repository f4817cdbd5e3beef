"""Fixtures of the libfranka tests: franka-sim in its own cached venv on a loopback address, and a
``wosplan serve`` daemon (a subprocess on a free loopback port) whose FR3 talks libfranka to it.

franka-sim's venv is created once under ``$XDG_CACHE_HOME/wosplan`` (``.ci/run`` pre-builds it);
libfranka's ports are fixed (1337, 1338), so each test module's server takes a random 127.x.y.z
address whose ports are free. Everything is stopped by pid.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from franka_util import Daemon, write_cell

from wosplan.drivers.libfranka.simulator import FrankaSim, ensure_mjcf, ensure_venv, free_loopback_host


@pytest.fixture(scope="session")
def franka_sim_python() -> Path:
    return ensure_venv()


@pytest.fixture(scope="session")
def franka_mjcf(franka_sim_python: Path) -> Path:
    return ensure_mjcf(franka_sim_python)


@pytest.fixture(scope="module")
def sim(
    franka_sim_python: Path, franka_mjcf: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[FrankaSim]:
    log = tmp_path_factory.mktemp("franka-sim") / "franka-sim.log"
    # the simulated arm gets the CPU first (a real arm has a controller of its own): on a loaded
    # machine a starved franka-sim stalled past libfranka's 1 s UDP timeout
    s = FrankaSim(franka_sim_python, franka_mjcf, free_loopback_host(), log=log, nice=-10)
    s.start()
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def daemon(sim: FrankaSim, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    folder = tmp_path_factory.mktemp("franka-cell")
    d = Daemon(write_cell(folder, sim.host), folder / "daemon.log")
    try:
        yield d
    finally:
        d.stop()
