#!/usr/bin/env python3
"""Buffered teleoperation (paper Section IV-D, Fig. 9): a Lite 6 leader, an FR3 follower.

A scripted operator path (smooth, with quick jerky moves and pauses) drives the Lite 6 leader
through single-waypoint ``rt-move-cartesian`` requests at 50 Hz (each 0.1 s ahead, ``on_infeasible:
"tail"``). Every 2 cycles (25 Hz) the leader's measured end-effector pose (``/state``'s ``pose``),
mapped by a fixed rigid transform (the leader's home pose onto the follower's), is appended to a
5-waypoint sliding buffer; the whole buffer, 0.04 s per waypoint, is sent to the FR3 over the
WebSocket with ``on_infeasible: "tail"``. Each request preempts the last; the oldest buffered pose
is due 0.04 s after the request, so the follower runs about 4 × 0.04 + 0.04 = 0.2 s behind.

Measured from ``/trace`` of both arms (FK of measured q on the client): the follower's delay
behind the mapped leader (the lag that best matches the two EE paths), the RMS tracking error with
and without that lag, and the largest step of the follower's reference acceleration between two
ticks. Plots one follower joint's q, qd, qdd over a dynamic and a gentle window (like Fig. 9B) and
the two EE paths.

``--timestamps`` also runs the follower with the daemon's timestamped waypoint extension
(``{"pose", "time"}``, ``time`` = robot-clock time at which the leader's pose was measured + 0.2 s)
and reports both: the delay is then fixed by the client, not by when each request arrives.

Sanity bounds (exit code 1 when one fails): every request answered ok; delay in [150, 300] ms;
RMS error after the delay <= 5 mm; acceleration steps within the FR3's jerk limit (j_max / 100 Hz).

    python examples/teleop.py                            # embedded lockstep daemon
    python examples/teleop.py --url http://127.0.0.1:8080
    python examples/teleop.py --timestamps --clock realtime
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _extras  # noqa: F401  (exits 2 naming the extra to install when matplotlib or httpx is missing)
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from _client import (
    ApiError,
    Check,
    ClientFK,
    Session,
    WosplanClient,
    add_common_args,
    finish,
    matrix_to_pose,
    pose_to_matrix,
    session,
)

NAME = "teleop"
LEADER, FOLLOWER = "lite6", "fr3"
LEADER_PERIOD = 0.02  # [s] 50 Hz
LEADER_AHEAD = 0.1  # [s] duration of each leader waypoint
EVERY = 2  # follower update every 2 leader cycles (25 Hz)
BUFFER = 5  # waypoints per follower request
BUFFER_DT = 0.04  # [s] per buffered waypoint
TS_DELAY = 0.2  # [s] --timestamps: each buffered pose is due this long after it was measured
JOINT = 3  # follower joint plotted (0-based: panda_joint4, as in the paper's Fig. 9B text)
DELAY_RANGE_MS = (150.0, 300.0)
RMS_AFTER_DELAY_MAX_MM = 5.0

# the operator: (duration [s], offset [m] from the leader's home, in its base frame); min-jerk between
# keypoints; a repeated keypoint is a pause. Short durations are the "jerks".
Script = list[tuple[float, tuple[float, float, float]]]
OPERATOR: Script = [
    (0.4, (0.0, 0.0, 0.0)),
    (1.5, (0.0, 0.05, 0.0)),  # gentle
    (0.5, (0.0, 0.05, 0.0)),  # pause
    (0.4, (0.04, 0.05, 0.03)),  # jerk
    (0.6, (0.04, -0.03, 0.03)),  # dynamic: 8 cm in 0.6 s
    (0.4, (0.04, -0.03, 0.03)),  # pause
    (2.0, (-0.03, -0.03, 0.0)),  # gentle
    (0.3, (-0.03, 0.0, 0.0)),  # jerk
    (0.3, (0.0, 0.0, 0.02)),  # jerk
    (0.5, (0.0, 0.0, 0.02)),  # pause
    (1.5, (0.0, 0.0, 0.0)),  # gentle, home
    (0.6, (0.0, 0.0, 0.0)),
]
QUICK = [*OPERATOR[:6], (1.2, (0.0, 0.0, 0.0)), (0.6, (0.0, 0.0, 0.0))]


def operator_offset(script: Script, t: float) -> np.ndarray:
    """The operator's offset [m] at ``t`` [s] from the start of ``script``."""
    prev = np.zeros(3)
    for dur, key in script:
        k = np.asarray(key)
        if t <= dur:
            s = t / dur
            return prev + (k - prev) * (10 * s**3 - 15 * s**4 + 6 * s**5)
        t -= dur
        prev = k
    return prev


def script_length(script: Script) -> float:
    return sum(d for d, _ in script)


@dataclass
class Stream:
    """What the teleop loop did: its time span and the follower's request answers."""

    t_start: float
    t_end: float
    leader_replies: int
    follower_answers: list[dict[str, Any]]
    errors: list[str]
    mapping: np.ndarray  # 4×4: leader base-frame pose -> follower base-frame pose


def teleoperate(s: Session, script: Script, timestamps: bool = False) -> Stream:
    """Run the 50 Hz leader / 25 Hz buffered follower loop over one WebSocket.

    With ``timestamps`` the buffered waypoints carry ``time`` (robot clock: when the leader's pose
    was measured + :data:`TS_DELAY`) instead of ``duration``: the daemon's timestamped extension."""
    client = s.client
    leader_home = client.state(LEADER)["pose"]
    follower_home = client.state(FOLLOWER)["pose"]
    mapping = pose_to_matrix(follower_home) @ np.linalg.inv(pose_to_matrix(leader_home))
    home = np.asarray(leader_home[:3])
    buffer: deque[tuple[list[float], float]] = deque(maxlen=BUFFER)  # (mapped pose, measured at)
    answers: list[dict[str, Any]] = []
    errors: list[str] = []
    n = round(script_length(script) / LEADER_PERIOD)
    with s.ws() as ws:
        t_start = client.now()
        wall0 = time.monotonic()
        for k in range(n):
            t = k * LEADER_PERIOD
            target = [*(home + operator_offset(script, t + LEADER_AHEAD)), *leader_home[3:]]
            single = {"waypoints": [{"pose": target, "duration": LEADER_AHEAD}], "on_infeasible": "tail"}
            lead = ws.send(LEADER, "rt-move-cartesian", single)
            try:
                ws.reply(lead)
            except ApiError as exc:  # reported at the end; a real stream goes on
                errors.append(f"leader t={t:.2f}: {exc}")
            if k % EVERY == 0:
                st = ws.request(LEADER, "get-state")
                buffer.append((matrix_to_pose(mapping @ pose_to_matrix(st["pose"])), float(st["time"])))
                if len(buffer) == BUFFER:
                    wps = ([{"pose": p, "time": ts + TS_DELAY} for p, ts in buffer] if timestamps
                           else [{"pose": p, "duration": BUFFER_DT} for p, _ in buffer])
                    payload = {"waypoints": wps, "on_infeasible": "tail"}
                    try:
                        answers.append(ws.request(FOLLOWER, "rt-move-cartesian", payload))
                    except ApiError as exc:
                        errors.append(f"follower t={t:.2f}: {exc}")
            if client.lockstep:
                client.wait(LEADER_PERIOD)
            else:
                time.sleep(max(0.0, wall0 + (k + 1) * LEADER_PERIOD - time.monotonic()))
        client.wait(1.0)  # let both arms come to rest
        return Stream(t_start, client.now(), n, answers, errors, mapping)


@dataclass
class Measured:
    t: np.ndarray
    leader: np.ndarray  # mapped leader EE positions, on the follower's ticks
    follower: np.ndarray
    delay_s: float
    rms_mm: float
    rms_after_delay_mm: float
    accel_step: float  # [rad/s²] largest |Δ qdd_ref| between two follower ticks
    accel_step_bound: float  # j_max / control_hz
    trace: dict[str, np.ndarray]


def measure(client: WosplanClient, stream: Stream) -> Measured:
    """Delay, RMS error and acceleration steps from the traces of both arms."""
    last = client.now() - stream.t_start + 0.5
    lt, ft = client.trace(LEADER, last), client.trace(FOLLOWER, last)
    lk, fk = ClientFK(LEADER), ClientFK(FOLLOWER)  # client-side FK, for measuring only
    lsel = (lt["t"] >= stream.t_start) & (lt["t"] <= stream.t_end)
    fsel = (ft["t"] >= stream.t_start) & (ft["t"] <= stream.t_end)
    l_mapped = np.array([(stream.mapping @ T)[:3, 3] for T in lk.poses(lt["q"][lsel])])
    t = ft["t"][fsel]
    follower = fk.positions(ft["q"][fsel])

    def leader_at(times: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(times, lt["t"][lsel], l_mapped[:, i]) for i in range(3)], axis=1)

    def rms(lag: float) -> float:
        ok = t - lag >= stream.t_start
        return float(np.sqrt(np.mean(np.sum((follower[ok] - leader_at(t[ok] - lag)) ** 2, axis=1))))

    lags = np.arange(0.0, 0.5001, 0.001)
    errs = np.array([rms(lag) for lag in lags])
    delay = float(lags[int(np.argmin(errs))])
    qdd = ft["qdd_ref"][fsel]
    cfg = fk.config
    j_max = cfg.limits.j_max
    bound = float(np.min(j_max)) / cfg.control_hz if j_max is not None else float("inf")
    return Measured(
        t, leader_at(t), follower, delay, 1e3 * rms(0.0), 1e3 * float(errs.min()),
        float(np.abs(np.diff(qdd, axis=0)).max()), bound, {k: v[fsel] for k, v in ft.items()},
    )


def windows(script: Script, t0: float) -> list[tuple[str, float, float]]:
    """A dynamic window (around the fastest keypoint move) and a gentle one (the slowest), 1.2 s each."""
    moves, t = [], t0
    prev = np.zeros(3)
    for dur, key in script:
        dist = float(np.linalg.norm(np.asarray(key) - prev))
        if dist > 0:
            moves.append((dist / dur, t, dur))
        t += dur
        prev = np.asarray(key)
    fast, slow = max(moves), min(moves)
    return [(name, start + dur / 2 - 0.6 + 0.2, start + dur / 2 + 0.6 + 0.2)
            for name, (_, start, dur) in (("dynamic", fast), ("gentle", slow))]


def plot(m: Measured, stream: Stream, wins: list[tuple[str, float, float]], out: Path, prefix: str) -> None:
    """Fig. 9B style (one follower joint over two windows) and the two EE paths."""
    tr = m.trace
    starts = np.array([a["start_time"] for a in stream.follower_answers])
    fig, axes = plt.subplots(3, 2, figsize=(9, 6), sharex="col")
    for col, (name, a, b) in enumerate(wins):
        sel = (tr["t"] >= a) & (tr["t"] <= b)
        t = tr["t"][sel]
        for row, (key, label) in enumerate((("q_ref", "q [rad]"), ("qd_ref", "qd [rad/s]"),
                                            ("qdd_ref", "qdd [rad/s²]"))):
            ax = axes[row, col]
            ax.plot(t, tr[key][sel, JOINT], "g-", lw=1.2, label="reference")
            if key == "q_ref":
                ax.plot(t, tr["q"][sel, JOINT], "r--", lw=1, label="measured")
                ax.set_title(f"{FOLLOWER} joint {JOINT + 1}, {name} phase", fontsize=9)
                ax.legend(fontsize=7)
            for s0 in starts[(starts >= a) & (starts <= b)]:
                ax.axvline(s0, color="b", lw=0.3, alpha=0.4)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[2, col].set_xlabel("robot-clock time [s]")
    fig.suptitle("blue lines: a new 5-waypoint request takes over (25 Hz)", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{prefix}joint.png", dpi=80)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(9, 5.5), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(m.t, m.leader[:, i], "k-", lw=1.2, label=f"{LEADER} (mapped)")
        ax.plot(m.t, m.follower[:, i], "r-", lw=1.2, label=FOLLOWER)
        ax.plot(m.t - m.delay_s, m.follower[:, i], "r:", lw=1,
                label=f"{FOLLOWER} shifted by -{1e3 * m.delay_s:.0f} ms")
        ax.set_ylabel(f"EE {'xyz'[i]} [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=3)
    axes[0].set_title(f"follower delay {1e3 * m.delay_s:.0f} ms, RMS error {m.rms_mm:.1f} mm "
                      f"({m.rms_after_delay_mm:.2f} mm after the delay)", fontsize=9)
    axes[2].set_xlabel("robot-clock time [s]")
    fig.tight_layout()
    fig.savefig(out / f"{prefix}paths.png", dpi=80)
    plt.close(fig)


def report(prefix: str, label: str, stream: Stream, m: Measured) -> tuple[dict[str, Any], list[Check]]:
    """The numbers and the sanity checks of one teleop run (keys prefixed with ``prefix``)."""
    results = {
        f"{prefix}leader_requests": stream.leader_replies,
        f"{prefix}follower_requests": len(stream.follower_answers),
        f"{prefix}errors": len(stream.errors),
        f"{prefix}delay_ms": round(1e3 * m.delay_s, 1),
        f"{prefix}rms_error_mm": round(m.rms_mm, 3),
        f"{prefix}rms_error_after_delay_mm": round(m.rms_after_delay_mm, 3),
        f"{prefix}max_accel_step_rad_s2": round(m.accel_step, 3),
        f"{prefix}accel_step_bound_rad_s2": round(m.accel_step_bound, 3),
    }
    lo, hi = DELAY_RANGE_MS
    checks = [
        Check(f"{label}every request answered ok", not stream.errors,
              "; ".join(stream.errors[:3]) or "no errors"),
        Check(f"{label}delay", lo <= 1e3 * m.delay_s <= hi,
              f"{1e3 * m.delay_s:.0f} ms in [{lo:.0f}, {hi:.0f}] ms"),
        Check(f"{label}RMS error after the delay", m.rms_after_delay_mm <= RMS_AFTER_DELAY_MAX_MM,
              f"{m.rms_after_delay_mm:.2f} mm <= {RMS_AFTER_DELAY_MAX_MM} mm"),
        Check(f"{label}acceleration steps within the jerk limit", m.accel_step <= 1.05 * m.accel_step_bound,
              f"{m.accel_step:.2f} rad/s² per tick <= 1.05 × {m.accel_step_bound:.1f}"),
    ]
    for e in stream.errors[:5]:
        print("error:", e)
    print(f"{label}follower {FOLLOWER} behind leader {LEADER}: {1e3 * m.delay_s:.0f} ms; "
          f"RMS error {m.rms_mm:.2f} mm, {m.rms_after_delay_mm:.2f} mm after the delay; "
          f"largest acceleration step {m.accel_step:.2f} rad/s²")
    return results, checks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teleop.py", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(parser, NAME)
    parser.add_argument(
        "--timestamps", action="store_true",
        help="also run the follower with timestamped waypoints ({pose, time}: robot-clock time the "
        f"leader pose was measured + {TS_DELAY} s; a daemon extension) and report both",
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    script = QUICK if args.quick else OPERATOR
    results: dict[str, Any] = {"example": NAME}
    checks: list[Check] = []
    with session(args) as s:
        served = {r["id"] for r in s.client.robots()}
        if not {LEADER, FOLLOWER} <= served:
            print(f"teleop needs robots {LEADER} and {FOLLOWER}; the daemon serves {sorted(served)}",
                  file=sys.stderr)
            return 2
        variants = [("", "", False)] + ([("ts_", "timestamps: ", True)] if args.timestamps else [])
        for prefix, label, timestamps in variants:
            stream = teleoperate(s, script, timestamps)
            m = measure(s.client, stream)
            plot(m, stream, windows(script, stream.t_start), args.out, f"teleop_{prefix}")
            res, chk = report(prefix, label, stream, m)
            results.update(res)
            checks += chk
    results["figures"] = sorted(p.name for p in args.out.glob("*.png"))
    return finish(results, checks, args.json)


if __name__ == "__main__":
    sys.exit(main())
