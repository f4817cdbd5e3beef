"""Teleoperation streams on the control grid (issue 19), over the real server's WebSocket, in lockstep.

FR3 follows the Cartesian figure-eight of :mod:`wosplan.bench.teleop_path` (joints up to about
1 rad/s), streamed as the paper's buffer: the last 5 samples, 0.04 s apart, at 25 Hz, in the
duration form and in the timestamped form (each sample due 0.2 s after it was taken). Each request
is sent with a delay after its sample: ±15 ms of jitter, or a reply delay that moves every fifth
request's switch tick by one or two control periods. Neither may refuse or stretch a request; the
limits hold between the ticks; the lag stays within the buffer's own length plus two periods; the
arm ends at rest when the stream stops; a steady stream's structure lookups hit the cache.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from server_util import Served, fk_positions, limits_of, running_server
from websockets.sync.client import connect

from wosplan.bench.teleop_path import operator_pose, stream_payload

HZ = 100.0
DT = 1.0 / HZ
SPACING, N = 0.04, 5
TS_DELAY = 0.2  # the timestamped form's client delay [s]
SECONDS = 3.0
STEADY_FROM = 1.2  # [s] after the start: the ease-in is over and the caches are warm
STALL, STALL_AT = 0.4, 20  # [s] the stall pattern's one late send, and its request


@pytest.fixture(scope="module")
def served() -> Iterator[Served]:
    with running_server() as s:
        yield s


def _send_delay(k: int, pattern: str, rng: np.random.Generator) -> float:
    """How long after its sample request ``k`` reaches the daemon [s]."""
    if pattern == "jitter":
        return 0.015 + rng.uniform(-0.015, 0.015)
    if pattern == "stall":  # the client stalls once; the requests due meanwhile follow at once
        return 0.002 + (STALL if k == STALL_AT else 0.0)
    periods = {"delay1": 1, "delay2": 2}[pattern]
    return 0.002 + (periods * DT if k % 5 == 3 else 0.0)


def _metric(served: Served, name: str) -> float:
    """fr3's value of counter ``name`` on /metrics."""
    prefix = f'{name}{{robot="fr3"}} '
    lines = [x for x in served.get("/metrics").text.splitlines() if x.startswith(prefix)]
    assert len(lines) == 1, (name, lines)
    return float(lines[0][len(prefix) :])


def _stream(served: Served, form: str, pattern: str, rate: float) -> dict[str, Any]:
    served.ok("POST", "/v1/robots/fr3/stop")
    served.advance(1.0)
    home = served.state("fr3")["pose"]
    svc = served.cell.robot("fr3")
    installed: list[Any] = []
    offer = svc.box.offer

    def recording_offer(res: Any, traj: Any, motion_id: Any) -> bool:
        ok = offer(res, traj, motion_id)
        if ok:
            installed.append(traj)
        return ok

    svc.box.offer = recording_offer  # type: ignore[method-assign]
    rng = np.random.default_rng(19)
    t0 = served.now() + 0.05
    replies, counters = [], {}
    try:
        with connect(served.ws_url, max_size=None) as ws:
            for k in range(round(SECONDS * rate)):
                if k == round(STEADY_FROM * rate):
                    counters = {m: _metric(served, m) for m in _COUNTERS}
                send_at = t0 + k / rate + _send_delay(k, pattern, rng)
                now = served.now()
                if send_at > now:  # else the previous request was later than this one's slot
                    served.advance(send_at - now)
                delay = TS_DELAY if form == "times" else None
                payload = stream_payload(home, k, rate, SPACING, delay=delay, t0=t0)
                ws.send(
                    json.dumps({"id": k, "robot_id": "fr3", "type": "rt-move-cartesian", "payload": payload})
                )
                reply = json.loads(ws.recv(timeout=60))
                assert reply["id"] == k
                replies.append(reply)
        after = {m: _metric(served, m) for m in _COUNTERS}
        served.advance(2.0)
    finally:
        del svc.box.offer
    return {
        "replies": replies,
        "installed": installed,
        "home": home,
        "t0": t0,
        "steady": {m: after[m] - counters[m] for m in _COUNTERS},
        "total": after,
        "trace": served.trace("fr3", 60.0),
    }


_COUNTERS = (
    "wosplan_plan_cache_hits_total",
    "wosplan_plan_cache_misses_total",
    "wosplan_ik_cache_hits_total",
    "wosplan_ik_cache_misses_total",
    "wosplan_plan_cache_warmed_total",
)


def _between_ticks(installed: list[Any], lim: Any) -> None:
    """Every installed trajectory, over the part that ran (to the next one's start; the last to
    its end), sampled 8 times per control period: within every limit."""
    for i, traj in enumerate(installed):
        end = installed[i + 1].start_time if i + 1 < len(installed) else traj.end_time
        t = np.arange(traj.start_time, end, DT / 8)
        if t.size == 0:
            continue
        s = traj.sample(t)
        tol = 1 + 1e-6
        assert np.all(s[:, 0] >= lim.q_min - 1e-9) and np.all(s[:, 0] <= lim.q_max + 1e-9)
        for row, bound, what in (
            (1, lim.v_max, "velocity"),
            (2, lim.a_max, "acceleration"),
            (3, lim.j_max, "jerk"),
        ):
            worst = float(np.max(np.abs(s[:, row]) / bound))
            assert worst <= tol, f"plan {i}: {what} at {worst:.4f} x its limit between ticks"


def _lag(served: Served, run: dict[str, Any], since: float = STEADY_FROM) -> tuple[float, float]:
    """The delay d [s] that best maps the dispatched TCP path onto the operator's path shifted by d,
    and the mean distance there [m] (steady part: from ``since`` [s] after the start)."""
    tr, t0, home = run["trace"], run["t0"], run["home"]
    m = (tr["t"] >= t0 + since) & (tr["t"] <= t0 + SECONDS)
    t, P = tr["t"][m], fk_positions(served.cell, "fr3", tr["q_ref"][m])
    best = (np.inf, 0.0)
    for d in np.arange(0.1, 0.35, 0.0025):
        ref = np.array([operator_pose(home, x - t0 - d)[:3] for x in t])
        best = min(best, (float(np.linalg.norm(P - ref, axis=1).mean()), float(d)))
    return best[1], best[0]


CASES = [
    (form, pattern, 25.0) for form in ("durations", "times") for pattern in ("jitter", "delay1", "delay2")
]
# 50 Hz: the paper's loop, which appends to its 0.04 s buffer every other cycle (a request repeats)
CASES += [("durations", "jitter", 50.0), ("times", "jitter", 50.0)]


@pytest.mark.parametrize(("form", "pattern", "rate"), CASES)
def test_stream_on_the_grid(served: Served, form: str, pattern: str, rate: float) -> None:
    run = _stream(served, form, pattern, rate)
    replies = run["replies"]
    refused = [r for r in replies if not r["ok"]]
    assert not refused, refused[:2]
    applied = [r["result"]["plan"]["applied"] for r in replies]
    lag, err = _lag(served, run)
    st = run["steady"]
    plan_hits = st["wosplan_plan_cache_hits_total"] / max(
        1.0, st["wosplan_plan_cache_hits_total"] + st["wosplan_plan_cache_misses_total"]
    )
    ik_hits = st["wosplan_ik_cache_hits_total"] / max(
        1.0, st["wosplan_ik_cache_hits_total"] + st["wosplan_ik_cache_misses_total"]
    )
    print(
        f"\n[{form}, {pattern}, {rate:g} Hz] tail {applied.count('tail')} none {applied.count('none')} "
        f"stretch {applied.count('stretch')}; lag {lag * 1e3:.1f} ms, path error {err * 1e3:.2f} mm; "
        f"steady structure hits {plan_hits:.3f}, IK hits {ik_hits:.3f}"
    )
    assert "stretch" not in applied
    bound = (TS_DELAY if form == "times" else N * SPACING) + 2 * DT
    assert lag <= bound + 1e-9
    assert err < 3e-3
    # a steady stream's structures come from a small set; 4 of 5 poses were in the previous request
    assert plan_hits > 0.95
    assert ik_hits >= 0.79
    # the hits are lookups that found the structure; what was built between requests is counted apart
    assert run["total"]["wosplan_plan_cache_warmed_total"] > 0
    lim = limits_of(served.cell, "fr3")
    _between_ticks(run["installed"], lim)
    # the stream stopped: at rest at the last pose's joints, within the limits all the way
    tr = run["trace"]
    assert np.abs(tr["qd_ref"][-1]).max() == 0.0 and np.abs(tr["qdd_ref"][-1]).max() == 0.0
    np.testing.assert_allclose(tr["q_ref"][-1], replies[-1]["result"]["joint_waypoints"][-1], atol=1e-9)


@pytest.mark.parametrize("form", ["durations", "times"])
def test_a_stream_that_falls_behind_catches_up_by_dropping_not_stretching(served: Served, form: str) -> None:
    """One send 0.4 s late, then the requests due meanwhile at once: the arm is behind the buffers
    it gets. The oldest waypoints are dropped (cheap looks, no stretch search), and the stream is
    back at its lag within a second."""
    run = _stream(served, form, "stall", 25.0)
    replies = run["replies"]
    assert all(r["ok"] for r in replies)
    applied = [r["result"]["plan"]["applied"] for r in replies]
    assert "stretch" not in applied
    planned = [len(r["result"]["plan"]["durations"]) for r in replies[STALL_AT:]]
    assert min(planned) < N  # it did fall behind: waypoints were dropped
    since = STALL_AT / 25.0 + STALL + 1.0
    lag, err = _lag(served, run, since)
    print(f"\n[{form}, stall] fewest planned {min(planned)}; lag {lag * 1e3:.1f} ms, err {err * 1e3:.2f} mm")
    bound = (TS_DELAY if form == "times" else N * SPACING) + 2 * DT
    assert lag <= bound + 1e-9
    assert err < 3e-3
    _between_ticks(run["installed"], limits_of(served.cell, "fr3"))
    tr = run["trace"]
    assert np.abs(tr["qd_ref"][-1]).max() == 0.0 and np.abs(tr["qdd_ref"][-1]).max() == 0.0
