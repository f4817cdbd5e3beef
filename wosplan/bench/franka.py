"""``wosplan bench franka``: the libfranka FR3 (against franka-sim) beside the pybullet FR3, one daemon.

One ``wosplan serve`` (real time) serves a cell of two FR3s: ``fr3`` on pybullet and ``franka``
through pylibfranka to a franka-sim started for the run (its own cached venv, a free loopback
address). For each arm, in the same run:

* reply latency of ``rt-move-cartesian``: a 25 Hz stream of single-waypoint requests, timed by the
  client (p50, p99, max) -- the daemon's reply, planning included;
* tracking: the paper's circle (18 waypoints, 0.5 s each); the largest distance from a waypoint
  to the TCP path measured by the driver (FK of the trace's measured q), and the largest joint
  error ``|q - q_ref|`` at the same tick (for libfranka it includes the driver's interpolation
  delay, 13 ms);
* missed cycles: the dispatcher's missed 100 Hz ticks for both; for libfranka also the share of
  its 1 kHz cycles the driver missed (counted from libfranka's durations) and libfranka's
  ``control_command_success_rate`` (franka-sim fills it).

Nothing is asserted: the figures are printed (``--json`` for one JSON object).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_parser", "run"]

CIRCLE_N, CIRCLE_R, SEGMENT = 18, 0.08, 0.5
ROBOTS = ("fr3", "franka")  # pybullet, libfranka


def _metric(text: str, name: str, robot: str) -> float:
    m = re.search(rf'^{name}{{robot="{robot}"}} (\S+)$', text, re.M)
    return float(m.group(1)) if m else math.nan


class _Client:
    def __init__(self, url: str) -> None:
        import httpx

        self.url = url
        self.http = httpx.Client(base_url=url + "/v1", timeout=60)

    def post(self, path: str, body: Any = None) -> Any:
        r = self.http.post(path, json=body)
        if r.status_code != 200:
            raise RuntimeError(f"POST {path}: {r.status_code} {r.text}")
        return r.json()

    def get(self, path: str, **kw: Any) -> Any:
        r = self.http.get(path, **kw)
        r.raise_for_status()
        return r.json()

    def metrics(self) -> str:
        return self.http.get(self.url + "/metrics").text

    def finish(self, robot: str, answer: dict[str, Any], timeout: float = 120.0) -> None:
        """Wait for the motion to end and the arm to catch up with its reference at rest."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            rec = self.get(f"/robots/{robot}/motions/{answer['motion_id']}")
            st = self.get(f"/robots/{robot}/state")
            if st["fault"]:
                raise RuntimeError(f"{robot} faulted: {st['fault']}")
            err = max(abs(a - b) for a, b in zip(st["q"], st["q_ref"], strict=True))
            if rec["status"] != "active" and err < 2e-3 and not any(st["qd_ref"]):
                return
            time.sleep(0.1)
        raise RuntimeError(f"{robot}: motion {answer['motion_id']} did not settle")


def _cartesian(c: _Client, robot: str, poses: list[list[float]], duration: float, policy: str = "stretch"):
    body = {"waypoints": [{"pose": p, "duration": duration} for p in poses], "on_infeasible": policy}
    return c.post(f"/robots/{robot}/rt-move-cartesian", body)


def _bench_robot(c: _Client, robot: str, model: Any, home: list[float], seconds: float) -> dict[str, Any]:
    c.finish(robot, c.post(f"/robots/{robot}/rt-move-joint", {"waypoints": [{"q": home, "duration": 3.0}]}))
    pose0 = c.get(f"/robots/{robot}/state")["pose"]
    centre, rpy = np.array(pose0[:3]), list(pose0[3:])
    m0 = c.metrics()
    # reply latency: a 25 Hz stream of targets on a small circle
    lat = []
    n = max(10, int(seconds * 25))
    for k in range(n):
        phi = 2 * math.pi * k / 50
        p = centre + np.array([0.03 * math.cos(phi) - 0.03, 0.03 * math.sin(phi), 0.0])
        t0 = time.perf_counter()
        ans = _cartesian(c, robot, [[*p.tolist(), *rpy]], 0.3)
        lat.append(time.perf_counter() - t0)
        time.sleep(max(0.0, 0.04 - (time.perf_counter() - t0)))
    c.finish(robot, ans)
    # tracking: the paper's circle
    start = centre + np.array([CIRCLE_R, 0.0, 0.0])
    c.finish(robot, _cartesian(c, robot, [[*start.tolist(), *rpy]], 1.5))
    ang = 2 * math.pi * np.arange(1, CIRCLE_N + 1) / CIRCLE_N
    wps = centre + CIRCLE_R * np.stack([np.cos(ang), np.sin(ang), 0 * ang], axis=1)
    ans = _cartesian(c, robot, [[*w.tolist(), *rpy] for w in wps], SEGMENT, "reject")
    c.finish(robot, ans)
    now = c.get(f"/robots/{robot}/state")["time"]
    tr = c.get(f"/robots/{robot}/trace", params={"last": now - ans["start_time"] + 0.2})
    sel = np.array(tr["t"]) >= ans["start_time"] - 1e-9
    q, q_ref = np.array(tr["q"])[sel], np.array(tr["q_ref"])[sel]
    path = np.array([model.fk_position(row) for row in q])
    gap = max(float(np.min(np.linalg.norm(path - w, axis=1))) for w in wps)
    m1 = c.metrics()

    def delta(name: str) -> float:
        return _metric(m1, name, robot) - _metric(m0, name, robot)

    ticks = delta("wosplan_dispatcher_ticks_total")
    missed_ticks = delta("wosplan_missed_ticks_total")
    cycles = delta("wosplan_driver_cycles_total")
    missed = delta("wosplan_driver_missed_cycles_total")
    lat_ms = np.array(lat) * 1e3
    return {
        "robot": robot,
        "reply_ms": {
            "p50": float(np.percentile(lat_ms, 50)),
            "p99": float(np.percentile(lat_ms, 99)),
            "max": float(lat_ms.max()),
            "n": len(lat),
        },
        "circle_waypoint_gap_mm": 1e3 * gap,
        "circle_joint_error_max_rad": float(np.abs(q - q_ref).max()),
        "dispatcher_missed_tick_share": missed_ticks / (ticks + missed_ticks)
        if ticks + missed_ticks
        else 0.0,
        "driver_missed_1khz_share": (missed / (cycles + missed)) if cycles + missed > 0 else None,
        "control_command_success_rate": None
        if math.isnan(_metric(m1, "wosplan_driver_command_success_rate", robot))
        else _metric(m1, "wosplan_driver_command_success_rate", robot),
    }


def run(seconds: float = 4.0) -> dict[str, Any]:
    """Run the bench; returns ``{"robots": [per-robot figures], "franka_sim": version}``."""
    from wosplan.config.loader import load_robot, robots_dir
    from wosplan.drivers.libfranka.simulator import (
        FRANKA_SIM_VERSION,
        FrankaSim,
        ensure_mjcf,
        ensure_venv,
        free_loopback_host,
    )
    from wosplan.kinematics.model import RobotModel

    python = ensure_venv()
    sim = FrankaSim(python, ensure_mjcf(python), free_loopback_host())
    with tempfile.TemporaryDirectory(prefix="wosplan-bench-franka-") as tmp, sim:
        folder = Path(tmp)
        src = robots_dir() / "fr3_libfranka.toml"
        (folder / "fr3_libfranka.toml").write_text(
            re.sub(r'(?m)^host = ".*"$', f'host = "{sim.host}"', src.read_text())
        )
        (folder / "fr3.toml").write_text((robots_dir() / "fr3.toml").read_text())
        (folder / "cell.toml").write_text(
            "".join(
                f'[[robots]]\nfile = "{f}"\nbase_pose = [0.0, {y}, 0.0, 0.0, 0.0, 0.0]\n\n'
                for f, y in (("fr3.toml", 0.0), ("fr3_libfranka.toml", 1.5))
            )
        )
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        env = {k: v for k, v in os.environ.items() if k != "WOSPLAN_TOKEN"}
        log = open(folder / "daemon.log", "w")  # noqa: SIM115 - closed below
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "wosplan.cli.main",
                "serve",
                "--cell",
                str(folder / "cell.toml"),
                "--port",
                str(port),
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
        )
        c = _Client(f"http://127.0.0.1:{port}")
        try:
            deadline = time.monotonic() + 120
            while True:
                if proc.poll() is not None:
                    raise RuntimeError((folder / "daemon.log").read_text()[-3000:])
                try:
                    if c.http.get(c.url + "/healthz", timeout=1).status_code == 200:
                        break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                time.sleep(0.2)
            out = []
            for robot, file in (("fr3", "fr3.toml"), ("franka", "fr3_libfranka.toml")):
                cfg = load_robot(folder / file)
                out.append(_bench_robot(c, robot, RobotModel(cfg), cfg.home.tolist(), seconds))
        finally:
            c.http.close()
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
            log.close()
    return {"franka_sim": FRANKA_SIM_VERSION, "robots": out}


def _text(res: dict[str, Any]) -> str:
    rows = [
        f"wosplan bench franka (franka-sim {res['franka_sim']}; one daemon, realtime)",
        f"{'robot':<8} {'driver':<10} {'reply p50/p99/max ms':>22} {'circle gap mm':>14} "
        f"{'|q-q_ref| rad':>14} {'missed ticks':>13} {'missed 1kHz':>12} {'cmd success':>12}",
    ]
    for r in res["robots"]:
        lat = r["reply_ms"]
        m1k = (
            "n/a" if r["driver_missed_1khz_share"] is None else f"{100 * r['driver_missed_1khz_share']:.2f}%"
        )
        ccs = (
            "n/a" if r["control_command_success_rate"] is None else f"{r['control_command_success_rate']:.2f}"
        )
        rows.append(
            f"{r['robot']:<8} {'pybullet' if r['robot'] == 'fr3' else 'libfranka':<10} "
            f"{lat['p50']:>7.2f}/{lat['p99']:>6.2f}/{lat['max']:>6.2f} {r['circle_waypoint_gap_mm']:>14.3f} "
            f"{r['circle_joint_error_max_rad']:>14.5f} {100 * r['dispatcher_missed_tick_share']:>12.2f}% "
            f"{m1k:>12} {ccs:>12}"
        )
    return "\n".join(rows)


def _main(args: argparse.Namespace) -> int:
    res = run(args.seconds)
    print(json.dumps(res, indent=1) if args.json else _text(res))
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "franka",
        help="the libfranka FR3 (franka-sim) beside the pybullet FR3",
        description=__doc__.split("\n\n", 1)[0],
    )
    p.add_argument("--seconds", type=float, default=4.0, help="length of the 25 Hz latency stream [s]")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_main)
