"""Helpers of the libfranka tests: a cell file for a franka-sim address, and a ``wosplan serve``
subprocess with an HTTP client."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from wosplan.drivers.libfranka.simulator import die_with_parent

REPO = Path(__file__).resolve().parents[2]
ROBOT_FILE = REPO / "configs" / "robots" / "fr3_libfranka.toml"
ROBOT = "franka"


def write_cell(folder: Path, host: str, *, edit: dict[str, str] | None = None) -> Path:
    """A cell with the libfranka FR3 at ``host`` (robot file edits: regex -> replacement)."""
    text = re.sub(r'(?m)^host = ".*"$', f'host = "{host}"', ROBOT_FILE.read_text())
    for pat, rep in (edit or {}).items():
        text = re.sub(pat, rep, text)
    (folder / "fr3_libfranka.toml").write_text(text)
    cell = folder / "cell.toml"
    cell.write_text('[[robots]]\nfile = "fr3_libfranka.toml"\nbase_pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n')
    return cell


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Daemon:
    """A ``wosplan serve`` subprocess and an HTTP client for it."""

    def __init__(self, cell: Path, log: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {k: v for k, v in os.environ.items() if k != "WOSPLAN_TOKEN"}
        self.log = log
        with open(log, "w") as fh:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "wosplan.cli.main",
                    "serve",
                    "--cell",
                    str(cell),
                    "--port",
                    str(self.port),
                ],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                preexec_fn=die_with_parent(),  # a killed test run leaves no daemon behind
            )
        self.http = httpx.Client(base_url=self.url + "/v1", timeout=30)
        deadline = time.monotonic() + 90
        while True:
            assert self.proc.poll() is None, log.read_text()
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)

    def get(self, path: str, **kw: Any) -> Any:
        r = self.http.get(path, **kw)
        assert r.status_code == 200, r.text
        return r.json()

    def post(self, path: str, body: Any = None, status: int = 200) -> Any:
        r = self.http.post(path, json=body)
        assert r.status_code == status, r.text
        return r.json()

    def state(self) -> dict[str, Any]:
        return self.get(f"/robots/{ROBOT}/state")

    def driver_metrics(self) -> dict[str, float]:
        text = httpx.get(self.url + "/metrics", timeout=10).text
        out = {}
        for name in (
            "wosplan_driver_cycles_total",
            "wosplan_driver_missed_cycles_total",
            "wosplan_driver_command_success_rate",
        ):
            m = re.search(rf'^{name}{{robot="{ROBOT}"}} (\S+)$', text, re.M)
            out[name] = float(m.group(1)) if m else float("nan")
        return out

    def wait_motion(self, motion_id: str, timeout: float = 60.0) -> dict[str, Any]:
        """The motion's record once it is no longer active (generous wall-clock wait)."""
        deadline = time.monotonic() + timeout
        while True:
            rec = self.get(f"/robots/{ROBOT}/motions/{motion_id}")
            if rec["status"] != "active":
                return rec
            assert time.monotonic() < deadline, rec
            time.sleep(0.1)

    def wait_settled(self, tol: float = 2e-3, timeout: float = 60.0) -> dict[str, Any]:
        """The state once the measured joints are within ``tol`` rad of the reference at rest (the
        arm, slower than real time under load, caught up)."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.state()
            err = max(abs(a - b) for a, b in zip(st["q"], st["q_ref"], strict=True))
            if st["fault"] is not None or (err < tol and max(map(abs, st["qd_ref"])) == 0.0):
                return st
            assert time.monotonic() < deadline, (err, st)
            time.sleep(0.1)

    def stop(self) -> None:
        self.http.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
