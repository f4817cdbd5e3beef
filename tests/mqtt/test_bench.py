"""``wosplan bench mqtt`` runs end to end (a smoke test: figures are checked for shape, not speed)."""

from __future__ import annotations

from wosplan.bench.mqtt import format_text, run


def test_bench_mqtt_reports_every_figure(broker):
    r = run(broker.url, seconds=0.4, subscribers=3, state_hz=20.0)
    for key in ("echo_mqtt", "teleop_ws", "teleop_mqtt"):
        assert r[key]["latency"]["n"] >= 5, key
        assert r[key]["errors"] == {}, (key, r[key]["errors"])
    assert r["teleop_mqtt"]["p50_over_echo"] > 0
    f = r["fanout"]
    assert f["subscribers"] == 3 and f["received_hz"]["min"] > 0
    assert f["spread"]["n"] >= 1 and f["age"]["n"] >= 3
    text = format_text(r)
    assert "teleop through broker" in text and "fan-out to 3 subscribers" in text
