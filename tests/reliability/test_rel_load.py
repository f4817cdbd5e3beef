"""Load on a realtime daemon: 3 robots each streamed teleoperation at 50 Hz from its own WebSocket
client, a state subscriber at 100 Hz and an HTTP poller, for ``WOSPLAN_LOAD_SECONDS`` (15 s in CI;
``wosplan bench soak`` runs the long ones).

The clients are ``python -m wosplan.bench.soak --url ...`` in a child process (their own GIL, as
real clients); the daemon is this process's uvicorn server. Every request gets a reply, the missed
ticks stay within the budget, the dispatched streams stay within the limits, figures are printed.

The missed-tick budget is against a floor measured in the same window: a bare fixed-rate loop
(:func:`wosplan.bench.floor.bare_loop`, the dispatchers' wait and their missed-tick rule) in a
thread of this process, so it shares the daemon's GIL and machine. A dispatcher may miss
:data:`FLOOR_FACTOR` times what that loop misses plus :data:`FLOOR_SLACK`, or
:data:`MISSED_TICK_BUDGET`, whichever is larger: on a machine too slow for this load (planning
threads holding the GIL through stretched plans) the bare loop misses as much, and that is the
machine, not the dispatcher.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

from rel_util import FloorThread

from wosplan.bench.soak import LIMIT_TOL, POS_TOL, rss_bytes

SECONDS = float(os.environ.get("WOSPLAN_LOAD_SECONDS", "15"))
#: Missed dispatcher ticks accepted, as a share of the ticks due. On this shared 2-core machine
#: an idle daemon already misses ~1 % (load average ~3 from other jobs) and ~5-9 % under this load;
#: a dedicated machine should use 0.02 (WOSPLAN_MISSED_TICK_BUDGET=0.02).
MISSED_TICK_BUDGET = float(os.environ.get("WOSPLAN_MISSED_TICK_BUDGET", "0.10"))
#: A dispatcher's missed share may also be this multiple of the bare loop's, plus FLOOR_SLACK.
FLOOR_FACTOR, FLOOR_SLACK = 2.0, 0.03
#: Share of the 50 Hz teleop periods a client must manage to send (it skips the periods it missed
#: waiting for a late reply): 35-75 % measured on a 2-core Xeon VM, 16 % once under heavy load from
#: other jobs, 6-7 % on a 2-core EPYC VM where the bare loop in the daemon's process missed 32 %
#: of its ticks (2026-12-21; planning threads through stretched plans hold the GIL). A liveness
#: floor only (every client keeps being served, 1 request a second): the requirement is that every
#: request sent gets its reply.
MIN_TELEOP_SHARE = float(os.environ.get("WOSPLAN_MIN_TELEOP_SHARE", "0.02"))


def test_load_three_teleop_streams_subscriber_and_poller(rt_server, log_guard):
    s = rt_server
    before = {r: s.cell.robot(r).dispatcher.metrics() for r in s.cell.robots}
    rss0 = rss_bytes()
    with FloorThread() as probe:
        proc = _soak(s.url)
    floor, floor_share = probe.figures, probe.missed_share
    budget = max(MISSED_TICK_BUDGET, FLOOR_FACTOR * floor_share + FLOOR_SLACK)
    assert proc.stdout, proc.stderr[-2000:]
    fig = json.loads(proc.stdout)["load"]
    rss1 = rss_bytes()
    after = {r: s.cell.robot(r).dispatcher.metrics() for r in s.cell.robots}
    lines = [
        f"\nload {SECONDS:g} s, daemon RSS {rss0 / 2**20:.0f} -> {rss1 / 2**20:.0f} MB; bare 100 Hz loop in "
        f"the daemon's process: {floor['missed_ticks']} missed of {floor['ticks'] + floor['missed_ticks']} "
        f"({100 * floor_share:.2f} %), missed-tick budget {100 * budget:.1f} %"
    ]
    for r in fig["robots"]:
        t, li = fig["teleop"][r], fig["limits"][r]
        # ticks over the load window itself (/metrics deltas taken by the client once it runs, so
        # that the child process's start-up is not counted)
        ticks, missed = fig["dispatch"][r]["ticks"], fig["dispatch"][r]["missed"]
        share = fig["dispatch"][r]["missed_share"]
        assert after[r]["ticks"] - before[r]["ticks"] >= ticks
        lat = t["latency"]
        lines.append(
            f"  {r}: teleop {t['sent']} sent ({t['rate_hz']:.1f} Hz), {t['ok']} ok, errors {t['errors']}, "
            f"lost {t['lost']}, late sends {t['late_sends']}; reply p50/p99/max {lat['p50_ms']:.1f}/"
            f"{lat['p99_ms']:.1f}/{lat['max_ms']:.1f} ms; ticks {ticks}, missed {missed} "
            f"({100 * share:.2f} %), lateness p99 {1e3 * after[r]['lateness_p99']:.2f} ms "
            f"max {1e3 * after[r]['lateness_max']:.1f} ms; "
            f"v {li['v']:.3f} a {li['a']:.3f} j {li['j']} jerk_max {li['jerk_max']:.0f} c1 {li['c1']:.3f} "
            f"gaps {li['gaps']}"
        )
        # every request got a reply, none was refused (tail); a client waits for each reply before
        # the next request, so its rate is bounded by the reply time on this loaded machine (printed)
        assert t["failure"] is None and t["lost"] == 0, t
        assert t["ok"] == t["sent"] and not t["errors"], t
        assert t["sent"] >= MIN_TELEOP_SHARE * 50 * SECONDS, t
        assert share <= budget, (r, missed, ticks, floor)
        assert after[r]["fault"] is None
        # limits (realtime acceleration: the known off-grid bug, see test_rel_limits.py)
        assert li["v"] <= 1 + LIMIT_TOL and li["pos_excess"] <= POS_TOL, li
        assert li["a"] <= 1 + LIMIT_TOL, li
        if li["j"] is not None:  # FR3: libfranka's 5000 rad/s³ at the control rate
            assert li["j"] <= 1 + LIMIT_TOL, li
        assert fig["at_rest_qd_ref"][r] == 0.0
    sub, poll = fig["subscriber"], fig["poller"]
    lines.append(
        f"  state subscriber {sub['rate_hz']} Hz, interval p99 {sub['interval']['p99_ms']:.1f} ms; "
        f"poller {poll['requests']} requests, /state p99 {poll['state']['p99_ms']:.1f} ms, "
        f"/healthz p99 {poll['healthz']['p99_ms']:.1f} ms, non-200 {poll['non_200']}"
    )
    print("\n".join(lines))
    assert sub.get("subscribed") and "failure" not in sub
    for r in fig["robots"]:
        assert sub["frames"][r] >= 0.5 * 100 * SECONDS, sub["frames"]
    assert not poll["non_200"] and poll["requests"] >= 0.5 * 40 * SECONDS
    assert rss1 - rss0 < 200 * 2**20


def _soak(url: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "wosplan.bench.soak", "--url", url, "--seconds", str(SECONDS), "--json",
         "--no-abuse"],
        capture_output=True,
        text=True,
        timeout=SECONDS + 120,
    )
