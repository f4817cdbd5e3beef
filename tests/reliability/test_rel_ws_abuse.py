"""WebSocket abuse on a realtime daemon: binary frames, invalid UTF-8, 1 MiB frames, a frame over
the protocol cap, 1000 frames in a burst, an abrupt disconnect with moves in flight, 200
connections opened and dropped. The server stays responsive, the robots keep dispatching and the
process's memory stays bounded (RSS before and after, from /proc/self/status)."""

from __future__ import annotations

import json
import logging
import time

import pytest
from rel_util import FloorThread, LogGuard
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from wosplan.bench.soak import rss_bytes, ws_abuse

INVALID_UTF8_LOG = "Invalid UTF-8 sequence received from client"

HEALTH_MS = 50.0
RSS_GROWTH_MB = 100.0


def test_websocket_abuse(rt_server, log_guard):
    s = rt_server
    log_guard.expect_traceback(INVALID_UTF8_LOG)  # known: see test_invalid_utf8_leaves_no_traceback
    ticks0 = {r: s.cell.robot(r).dispatcher.ticks for r in s.cell.robots}
    rss0 = rss_bytes()
    t0 = time.monotonic()
    with FloorThread() as probe:  # the floor: a bare 100 Hz loop sharing this process's GIL
        out = ws_abuse(s.url)
    elapsed = time.monotonic() - t0
    rss1 = rss_bytes()
    ticks1 = {r: s.cell.robot(r).dispatcher.ticks for r in s.cell.robots}
    h = out["healthz_during"]
    print(
        f"\nabuse {elapsed:.1f} s: {out}\nRSS {rss0 / 2**20:.0f} -> {rss1 / 2**20:.0f} MB; ticks "
        f"{ {r: ticks1[r] - ticks0[r] for r in ticks0} }; bare 100 Hz loop {probe.figures}"
    )
    assert out["binary"] == "invalid_request" and out["big_binary"] == "invalid_request"
    assert out["big_text"] == "payload_too_large"
    assert out["open_after_bad_frames"]
    assert out["invalid_utf8_close"] == 1007 and out["oversize_close"] == 1009
    b = out["burst"]
    assert b["replies"] == b["frames"] == 1000 and b["ok"] == 250 and b["valid_ids_answered"] == 500
    assert out["ws_connections_after"] == 0  # every dropped connection was cleaned up
    # responsive: /healthz under 50 ms (typical during the abuse; always afterwards)
    assert h["n"] >= 10 and h["p50_ms"] < HEALTH_MS, h
    assert out["healthz_after_ms"] < HEALTH_MS
    # the robots kept dispatching (100 Hz each): 80 % of the ticks due, or of those the bare loop
    # kept in the same window and process (a machine where any thread of the daemon misses them)
    due = min(100 * elapsed, probe.figures["ticks"])
    for r in ticks0:
        assert ticks1[r] - ticks0[r] >= 0.8 * due, (r, ticks1[r] - ticks0[r], elapsed, probe.figures)
        assert s.state(r)["fault"] is None
    assert (rss1 - rss0) / 2**20 < RSS_GROWTH_MB, (rss0, rss1)


def test_invalid_utf8_leaves_no_traceback_in_the_log(rt_server):
    guard = LogGuard()
    logging.getLogger().addHandler(guard)
    try:
        with connect(rt_server.ws_url, open_timeout=10) as ws:
            ws.send(b'{"id": \xff}', text=True)
            with pytest.raises(ConnectionClosed):  # closed with 1007, as the abuse test checks
                json.loads(ws.recv(timeout=10))
        time.sleep(0.2)
    finally:
        logging.getLogger().removeHandler(guard)
    assert not [r for r in guard.records if r.exc_info], [r.getMessage() for r in guard.records]
