"""Smoke tests of ``wosplan bench e2e`` and ``wosplan bench tail``: a handful of samples, the output
parses, the figures are present, positive and finite.

No timing assertions: timing never fails CI (the teleop goals are reported, never asserted).
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

import pytest

from wosplan.bench import e2e
from wosplan.cli.main import main as wosplan_main


def _positive(summary: dict[str, Any] | None, what: str) -> None:
    assert summary is not None, what
    assert summary["n"] >= 1, what
    for key in ("min_ms", "p50_ms", "p99_ms", "max_ms"):
        assert math.isfinite(summary[key]) and summary[key] > 0, (what, key)
    assert summary["min_ms"] <= summary["p50_ms"] <= summary["p99_ms"] <= summary["max_ms"], what


def _resources(res: dict[str, Any], robots: set[str], subprocess: bool) -> None:
    assert res["wall_s"] > 0 and math.isfinite(res["cpu_fraction"]) and res["cpu_fraction"] > 0
    if subprocess:  # the daemon's CPU (from /proc/<pid>/stat) and the client's, separately
        assert math.isfinite(res["client_cpu_fraction"]) and res["client_cpu_fraction"] > 0
        assert res["cpu_scope"] == "daemon process" and "cpu_threads" not in res
    else:
        assert "client_cpu_fraction" not in res and res["cpu_threads"]
    assert len(res["loadavg"]) == 3
    # the realtime daemon's physics runs in its child process, which steps at 1 kHz: it uses CPU
    assert math.isfinite(res["physics_cpu_fraction"]) and res["physics_cpu_fraction"] > 0
    assert set(res["dispatch"]) == robots
    for d in res["dispatch"].values():
        assert d["ticks"] > 0 and d["missed_ticks"] >= 0
        for key in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms"):
            assert d[key] is None or d[key] >= 0, key
    floor = res["floor"]  # the bare loop run beside the scenario, in its own process
    if not subprocess:
        assert floor is None  # in-process is for machines that cannot spawn: no floor
        return
    assert floor is not None and floor["control_hz"] == e2e.FLOOR_HZ
    assert floor["ticks"] > 0 and floor["missed_ticks"] >= 0 and floor["lateness_max_ms"] >= 0


def test_bench_e2e_quick_json_has_every_figure(capsys: pytest.CaptureFixture[str]) -> None:
    # the default: the daemon in a child process, every daemon figure read over the wire
    code = wosplan_main(["bench", "e2e", "--quick", "--json", "--seconds", "1"])
    assert code == 0
    r = json.loads(capsys.readouterr().out)
    assert r["daemon"] == "subprocess"
    robots = {"fr3", "lite6", "ur5"}
    assert r["machine"]["cores"] >= 1 and len(r["loadavg_start"]) == 3
    for key in ("line", "circle"):
        _positive(r["offline"][key]["latency"], f"offline {key}")
        _positive(r["offline"][key]["plan"], f"offline {key} plan")
    for name in ("interruptible", "teleop_ws", "teleop_http"):
        _positive(r[name]["latency"], name)
        _positive(r[name]["plan"], f"{name} plan")
        _positive(r[name]["ik"], f"{name} ik")
    assert set(r["three_robots"]["robots"]) == robots
    for rid, f in r["three_robots"]["robots"].items():
        _positive(f["latency"], f"three_robots {rid}")
    for name in ("offline", "interruptible", "teleop_ws", "teleop_http", "three_robots", "streaming"):
        _resources(r[name]["resources"], robots, subprocess=True)
    cases = {k: v for k, v in r["streaming"].items() if k != "resources"}
    assert set(cases) == {f"{hz}hz_{p}" for hz in (25, 50) for p in ("tail", "reject", "tail_timestamped")}
    for key, f in cases.items():
        _positive(f["latency"], key)
        assert 0 <= f["refused"] <= f["requests"]
        if f["refused"] < f["requests"]:  # something was planned: the follower lag was measured
            assert f["lag_ms"] is not None and f["lag_ms"] >= 0, key
    assert r["targets"]["http_over_ws_p50"] > 0
    mc = r["machine_cold"]  # the request's own steps, warm and after an idle gap, before the daemon
    assert mc["robot"] == "fr3" and mc["samples"] == 20 and mc["idle_ms"] == e2e.COLD_IDLE_MS
    assert mc["warm_ms"] > 0 and mc["cold_ms"] > 0 and mc["ratio"] == mc["cold_ms"] / mc["warm_ms"]
    assert r["targets"]["teleop_ws_p50_ms"]["cold_steps_ms"] == mc["cold_ms"]
    assert set(r["targets"]["three_robots_no_missed_tick"]["measured"]) == robots
    assert r["targets"]["three_robots_no_missed_tick"]["floor_missed"] >= 0
    ts = r["teleop_stream"]  # the FR3 streams of wosplan bench teleop, both timings, beside their echo
    assert ts["floor"]["25"]["p50_ms"] > 0
    assert set(ts["streams"]) == {f"{t} 25hz {f}" for t in ("grid", "paper") for f in ("durations", "times")}
    for key, f in ts["streams"].items():
        _positive(f["reply"], f"teleop_stream {key}")
        assert f["requests"] > 0 and 0 <= f["refused"] <= f["requests"] and f["stretched"] >= 0, key
        assert 0 < f["plan_p50_ms"] <= f["plan_p99_ms"], key
    assert set(ts["targets"]) == {"grid 25hz durations", "grid 25hz times"}
    for t in ts["targets"].values():  # a 1 s stream ends before its steady part: no lag to meet
        assert t["lag"] is None and t["path_error"] is None, t
        assert all(isinstance(v, bool) for k, v in t.items() if k not in ("lag", "path_error")), t


def test_bench_e2e_inprocess_json_and_text() -> None:
    # --daemon inprocess (machines where spawning is not possible): one run, its JSON and text report
    r = e2e.run(0.3, quick=True, scenarios=("teleop_ws",), daemon="inprocess")
    text = e2e.format_text(r)
    assert "[teleop_ws]" in text and "targets" in text and "load average" in text and "in-process" in text
    assert "cold penalty" in text and "after the idle gap" in text
    j = json.loads(json.dumps(e2e.public(r)))
    assert j["daemon"] == "inprocess" and "three_robots" not in j
    _positive(j["teleop_ws"]["latency"], "teleop_ws")
    _resources(j["teleop_ws"]["resources"], {"fr3", "lite6", "ur5"}, subprocess=False)


def test_bench_e2e_daemon_flag() -> None:
    parser = argparse.ArgumentParser()
    e2e.add_parser(parser.add_subparsers())
    assert parser.parse_args(["e2e"]).daemon == "subprocess"
    assert parser.parse_args(["e2e", "--daemon", "inprocess"]).daemon == "inprocess"
    with pytest.raises(SystemExit):
        parser.parse_args(["e2e", "--daemon", "thread"])


def test_metrics_parser_reads_the_dispatcher_figures() -> None:
    from wosplan.bench._common import dispatch_metrics, lateness_delta
    from wosplan.dispatch.metrics import LatencyHistogram
    from wosplan.server.metrics import ServerCounters, render

    def snap(values: list[float], ticks: int, missed: int) -> dict[str, Any]:
        h = LatencyHistogram()
        for v in values:
            h.observe(v)
        disp = {"lateness": h.snapshot(), "ticks": ticks, "missed_ticks": missed, "control_hz": 100.0}
        empty = LatencyHistogram().snapshot()
        return {"ik_time": empty, "plan_time": empty, "dispatcher": disp, "requests": {}, "errors": {}}

    m0 = dispatch_metrics(render([("fr3", snap([1e-4], 10, 1))], ServerCounters()))
    m1 = dispatch_metrics(render([("fr3", snap([1e-4, 3e-4, 3e-4, 0.5], 20, 3))], ServerCounters()))
    assert set(m1) == {"fr3"} and m1["fr3"]["ticks"] == 20 and m1["fr3"]["missed_ticks"] == 3
    assert m1["fr3"]["lateness"]["counts"][-1] == 4 and math.isinf(m1["fr3"]["lateness"]["buckets"][-1])
    h = LatencyHistogram(tuple(b for b in m1["fr3"]["lateness"]["buckets"] if math.isfinite(b)))
    h.max = math.inf
    d = lateness_delta(m0["fr3"], m1["fr3"], h)
    assert d["ticks"] == 10 and d["missed_ticks"] == 2 and not d["lateness_max_exact"]
    assert 0 < d["lateness_p50_ms"] <= d["lateness_p99_ms"] <= d["lateness_max_ms"] == 1000.0


def test_bench_tail_json_rows(capsys: pytest.CaptureFixture[str]) -> None:
    code = wosplan_main(["bench", "tail", "--json", "--speeds", "0.1", "1.0", "2.0", "--repeats", "1"])
    assert code == 0
    r = json.loads(capsys.readouterr().out)
    assert [x["v"] for x in r["rows"]] == [0.1, 1.0, 2.0]
    for x in r["rows"]:
        assert x["applied"] in ("none", "tail", "stretch")
        assert x["tail_extension_s"] >= 0 and x["estimate_s"] >= 0 and x["plan_ms"] > 0
        assert 0 < x["peak_acc"] <= x["a_max"] * (1 + 1e-6)
    # a faster stream needs a longer stop
    assert r["rows"][-1]["tail_extension_s"] > r["rows"][0]["tail_extension_s"]


def test_a_cold_probe_that_cannot_run_does_not_stop_the_bench(monkeypatch: pytest.MonkeyPatch) -> None:
    from wosplan.bench import cold
    from wosplan.errors import WosplanError

    def fail(*a: Any, **k: Any) -> None:
        raise WosplanError("no fr3 here")

    monkeypatch.setattr(cold, "run", fail)
    assert e2e._cold_probe(3) is None
