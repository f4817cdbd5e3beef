"""The bench modules' shared helpers, the echo floor and the report table.

No timing assertions: figures are checked for shape and consistency, never for speed.
"""

from __future__ import annotations

import ast
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.processes import ended

import wosplan.bench
from wosplan.bench import _common, echo, qp, report
from wosplan.bench.cli import MODULES
from wosplan.errors import ValidationError

BENCH = Path(wosplan.bench.__file__).parent


def _private_uses(path: Path) -> list[str]:
    """Private names of other ``wosplan.bench`` modules that ``path`` imports or reads."""
    tree = ast.parse(path.read_text(), str(path))
    modules: set[str] = set()  # local names bound to a bench module
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("wosplan.bench"):
            for a in node.names:
                if node.module == "wosplan.bench":
                    modules.add(a.asname or a.name)
                    if a.name.startswith("_") and a.name != "_common":
                        found.append(f"{node.module}.{a.name}")
                elif a.name.startswith("_"):
                    found.append(f"{node.module}.{a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("wosplan.bench."):
                    modules.add(a.asname or a.name)
    for node in ast.walk(tree):
        private = isinstance(node, ast.Attribute) and node.attr.startswith("_") and node.attr[1:2] != "_"
        if private and isinstance(node.value, ast.Name) and node.value.id in modules:
            found.append(f"{node.value.id}.{node.attr}")
    return found


def test_no_bench_module_uses_another_ones_private_names() -> None:
    files = sorted(BENCH.glob("*.py"))
    assert len(files) >= 8
    bad = {p.name: u for p in files if (u := _private_uses(p))}
    assert bad == {}


def test_the_checker_sees_a_private_import(tmp_path: Path) -> None:
    p = tmp_path / "m.py"
    p.write_text("from wosplan.bench.qp import _target\nfrom wosplan.bench import e2e\ne2e._Meter\n")
    assert _private_uses(p) == ["wosplan.bench.qp._target", "e2e._Meter"]


def test_every_registered_module_exists() -> None:
    assert {f"{m}.py" for m in MODULES} <= {p.name for p in BENCH.glob("*.py")}


def test_summary_of_an_empty_sample() -> None:
    with pytest.raises(ValidationError, match="empty"):
        _common.summarize([])
    s = _common.summarize([], (50, 95), allow_empty=True)
    assert s["n"] == 0 and set(s) == {"n", "min_ms", "p50_ms", "p95_ms", "max_ms", "mean_ms"}
    assert all(math.isnan(v) for k, v in s.items() if k != "n")
    with pytest.raises(ValidationError, match="finite"):
        _common.summarize([1.0, math.inf])


def test_strict_json_replaces_non_finite_floats() -> None:
    assert _common.strict_json({"a": [1.0, math.nan], "b": (math.inf,), "c": "x"}) == {
        "a": [1.0, None],
        "b": [None],
        "c": "x",
    }


def test_lateness_delta_from_metrics_text_builds_its_own_histogram() -> None:
    from wosplan.dispatch.metrics import LatencyHistogram
    from wosplan.server.metrics import ServerCounters, render

    def text(values: list[float], ticks: int) -> str:
        h = LatencyHistogram()
        for v in values:
            h.observe(v)
        disp = {"lateness": h.snapshot(), "ticks": ticks, "missed_ticks": 0, "control_hz": 100.0}
        empty = LatencyHistogram().snapshot()
        snap = {"ik_time": empty, "plan_time": empty, "dispatcher": disp, "requests": {}, "errors": {}}
        return render([("fr3", snap)], ServerCounters())

    m0 = _common.dispatch_metrics(text([1e-4], 1))["fr3"]
    m1 = _common.dispatch_metrics(text([1e-4, 3e-4, 4e-4], 3))["fr3"]
    assert m1["faulted"] is False and math.isnan(m1["lateness_max"])
    d = _common.lateness_delta(m0, m1)
    # two ticks in the (2e-4, 5e-4] bucket: the upper bound is the best max /metrics can tell
    assert d["ticks"] == 2 and d["lateness_max_ms"] == pytest.approx(0.5) and not d["lateness_max_exact"]
    assert 0.2 < d["lateness_p50_ms"] <= d["lateness_p99_ms"] <= 0.5
    names = {n for n, _, _ in _common.parse_metrics(text([], 0))}
    assert "wosplan_ws_connections" in names  # an unlabelled sample is parsed too


def test_proc_readers_see_this_process() -> None:
    import os

    assert _common.proc_cpu(os.getpid()) > 0 and _common.rss_bytes() > 0
    assert math.isnan(_common.proc_cpu(2**22 + 12345))  # no such pid
    assert isinstance(_common.child_pids(os.getpid()), list)


def test_paced_sends_every_slot() -> None:
    assert [k for k, _ in _common.paced(200.0, 0.05)] == list(range(10))


def test_echo_floor_answers_over_both_transports() -> None:
    r = echo.run(0.2, rate=50.0)
    for key in ("ws", "http"):
        assert r[key]["n"] == 10 and 0 < r[key]["p50_ms"] <= r[key]["max_ms"], key
    assert "WebSocket round trip" in echo.format_text(r)


def _e2e_like() -> dict[str, Any]:
    lat = {"n": 5, "min_ms": 1.0, "p50_ms": 2.0, "p90_ms": 3.0, "p99_ms": 4.0, "max_ms": 5.0, "mean_ms": 2.5}
    floor = {"control_hz": 100.0, "ticks": 98, "missed_ticks": 2, "lateness_p99_ms": 1.0}
    disp = {"fr3": {"ticks": 96, "missed_ticks": 4, "lateness_p99_ms": 3.0}}
    return {"teleop_ws": {"latency": lat, "resources": {"floor": floor, "dispatch": disp}}}


def test_report_puts_each_figure_beside_its_floor(tmp_path: Path) -> None:
    q = qp.public(qp.run(qp.QPBenchConfig(samples=3, ruckig_samples=0, binding_samples=2)))
    ws = {"n": 5, "min_ms": 0.5, "p50_ms": 1.0, "p90_ms": 1.5, "p99_ms": 2.0, "max_ms": 2.0, "mean_ms": 1.0}
    r = {
        "date": "2026-01-01 00:00 UTC",
        "command": "wosplan bench report --quick",
        "machine": _common.machine_info(),
        "loadavg_start": [0.5, 0.5, 0.5],
        "qp": q,
        "echo": {"ws": ws, "http": ws},
        "e2e": _e2e_like(),
        "teleop": {
            "floor": {"25": ws},
            "streams": {
                "grid 25hz times": {
                    "reply": {**ws, "p50_ms": 3.0, "p99_ms": 7.0}, "plan_p50_ms": 0.25, "plan_p99_ms": 1.5,
                    "plan_cpu_p99_ms": 0.8, "stretched": 1, "requests": 125, "refused": 0, "lag_ms": 201.0,
                },
            },
        },
    }
    loaded = {"reply": {**ws, "p50_ms": 4.0, "p99_ms": 9.0}, "stretched": 1, "requests": 125,
              "path_error_mm": 2.0, "lag_ms": 199.0}  # fmt: skip
    r["teleop_load"] = {
        "load": {"hogs": 2, "busy_ms": 30.0, "period_ms": 50.0, "stall": 0.3},
        "floor": {"25": {**ws, "p50_ms": 2.0}},
        "streams": {
            "grid 25hz durations #1": loaded,
            "paper 25hz durations #1": {**loaded, "stretched": 90, "path_error_mm": 8.0, "lag_ms": 260.0},
            "grid 25hz durations #2": {**loaded, "path_error_mm": 99.0},  # one row per stream: the first
        },
    }
    r["heap"] = {"stream_seconds": 4.0, "tracked": 90000, "tracked_frozen": 4000, "unfrozen_ms": 80.0,
                 "frozen_ms": 0.5}  # fmt: skip
    table = {row[0]: row for row in report.rows(r)}
    gc_row = table["full garbage collection (every thread paused), start-up heap frozen, after a 4 s stream: "
                   "4000 objects walked"]  # fmt: skip
    assert gc_row[1:] == ("0.5 ms", "the same collection unfrozen: 90000 objects", "80 ms", "1/160")
    load = "fr3 stream, 25 Hz, durations form, 2 CPU hogs at 60%, one 0.3 s client stall"
    assert table[f"{load}: reply, p50"][3:] == ("2 ms", "2×") and table[f"{load}: reply, p99"][4] == "4.5×"
    assert table[f"{load}: stretched, path error, lag"][1:] == (
        "1/125, 2.0 mm, 199 ms", "paper's timing, same load and stall", "90/125, 8.0 mm, 260 ms", "0.25×"
    )
    stream = "fr3 stream, 25 Hz, times form, grid timing"
    assert table[f"{stream}: reply, p50"][4] == "3×" and table[f"{stream}: reply, p99"][4] == "3.5×"
    assert table[f"{stream}: reply p99 against the echo's p50"][3:] == ("1 ms", "7×")
    row = table[f"{stream}: plan p50 / p99 (its CPU p99), stretched, refused, lag"]
    assert row[1] == "0.25 ms / 1.5 ms (0.8 ms), 1/125, 0, 201 ms"
    plan = table["plan, ur5, 5 waypoints at 20 Hz, durations seen before, p50"]
    assert plan[2] == "paper's method, same requests"
    ratio = q["plan"]["p50_ms"] / q["baseline"]["p50_ms"]
    assert plan[4] == (f"{ratio:.3g}×" if ratio >= 0.1 else f"1/{1 / ratio:.0f}")
    bd = next(v for k, v in table.items() if k.startswith("plan, a limit binds") and k.endswith("p99"))
    assert bd[2] == "paper's method, same requests" and bd[4] != "–"
    assert table["fr3 teleop reply, WebSocket, 5 poses at 25 Hz, p99"][4] == "2×"  # 4 ms / 2 ms
    assert table["fr3 tick lateness during teleop_ws, p99"][4] == "3×"
    assert table["fr3 missed ticks during teleop_ws"][1:] == ("4 of 100", "bare 100 Hz loop, same window",
                                                             "2 of 100", "2×")  # fmt: skip
    text = report.render(r)
    assert "2026-01-01 00:00 UTC" in text and r["machine"]["cpu"] in text and "osqp" in text
    assert text.count("\n| ") == len(table) + 1  # the header and one line per figure



def test_every_timed_step_of_the_request_path_bench_exists_and_is_timed() -> None:
    """A renamed or moved step breaks this test, not the bench's table (a step left untimed would
    drop out of it silently); a wrapped step still returns what it returned."""
    from collections import defaultdict

    import wosplan.server.ws as ws
    from wosplan.bench import request_path

    labels = [label for label, *_ in request_path.STEPS]
    assert len(set(labels)) == len(labels)
    originals = []
    for _, where, module, path in request_path.STEPS:
        assert where in ("loop", "robot")
        owner, name, fn = request_path._target(module, path)
        assert callable(fn), (module, path)
        originals.append((owner, name, fn))
    acc: dict[str, list[tuple[float, float]]] = defaultdict(list)
    try:
        t0 = time.perf_counter()
        request_path._install_timers(acc)
        assert ws.load_object('{"a": 1}', "frame", "{}") == {"a": 1}
        ((end, dt),) = acc["  JSON parse of the frame"]
        assert t0 <= end <= time.perf_counter() and 0.0 <= dt <= end - t0
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)
    assert ws.load_object('{"b": 2}', "frame", "{}") == {"b": 2}
    assert len(acc["  JSON parse of the frame"]) == 1  # restored: no longer timed


def test_request_path_gaps_run_from_each_mark_to_the_next_one_after_it() -> None:
    """A wait is measured from a step's end (or start) to the first start (or end) of the next
    step at or after it; marks outside the stream's window are left out."""
    from wosplan.bench import request_path

    steps = {label for label, *_ in request_path.STEPS}
    for _, _where, src, dst in request_path.GAPS:
        for step, side in (src, dst):
            assert step in steps and side in ("start", "end")
    hand, work = "  hand-over to the planning thread", "move_cartesian (total)"
    # (end, duration); the hand-over ending at 0.5 has no move of its own (an HTTP joint move)
    acc = {hand: [(0.5, 0.1), (1.0, 0.1), (2.0, 0.1), (9.0, 0.1)],
           work: [(1.5, 0.4), (2.9, 0.5), (9.5, 0.2)]}  # starts 1.1, 2.4, 9.3  # fmt: skip
    out = request_path.gaps(acc, 0.0, 5.0)
    np.testing.assert_allclose(out["wait for the planning thread to start"], [0.1, 0.4])
    frame, send = "frame: parse, checks, hand-over (total)", "frame send (starlette, uvicorn, websockets)"
    out = request_path.gaps({frame: [(1.2, 0.2)], send: [(0.5, 0.1), (3.0, 0.5)]}, 0.0, 5.0)
    np.testing.assert_allclose(out["in the daemon: frame parse to reply sent"], [2.0])  # 1.0 to 3.0


def test_request_path_table_puts_the_reply_beside_the_echo() -> None:
    from wosplan.bench.request_path import format_text

    step = {"where": "robot", "n": 3, "p50_ms": 0.2, "p90_ms": 0.3, "p99_ms": 0.4}
    r = {
        "rate_hz": 25.0, "form": "durations", "seconds": 5.0, "steps": {"  IK": step},
        "reply": {"n": 125, "p50_ms": 2.0, "p90_ms": 3.0, "p99_ms": 4.0},
        "echo": {"n": 75, "p50_ms": 0.8, "p90_ms": 0.9, "p99_ms": 1.0},
    }  # fmt: skip
    text = format_text(r)
    assert "  IK" in text and "robot" in text
    assert "reply p50 = 2.50x the echo's" in text


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux scheduling")
def test_realtime_clients_raise_this_thread_and_children_start_normal() -> None:
    from wosplan.bench._common import normal_priority_here, realtime_clients
    from wosplan.dispatch.priority import request_priorities

    def sched() -> tuple[int, int]:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    before = sched()
    want = request_priorities(20)[0]
    with realtime_clients(20) as prio:
        assert prio == want
        inside = sched()
        with normal_priority_here():
            lowered = sched()
            child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                                   capture_output=True, text=True, check=True)  # fmt: skip
        after_child = sched()
    assert sched() == before  # restored on exit
    if want is None:  # the OS refuses SCHED_FIFO here: a no-op
        assert inside == before
        return
    assert inside == (os.SCHED_FIFO, want) and after_child == inside
    assert lowered == (os.SCHED_OTHER, 0) and int(child.stdout) == os.SCHED_OTHER


_BENCH_THAT_HANGS = """
import sys, time
from wosplan.bench._common import free_port, serve_child
port = free_port()
with serve_child(["-m", "wosplan.bench.echo", "--port", str(port)], f"http://127.0.0.1:{port}",
                 name="the echo server") as pid:
    print(pid, flush=True)
    time.sleep(600)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_server_child_ends_with_a_bench_killed_from_outside() -> None:
    bench = subprocess.Popen([sys.executable, "-c", _BENCH_THAT_HANGS], stdout=subprocess.PIPE, text=True)
    child = None
    try:
        child = int(bench.stdout.readline())
        assert not ended(child)
        bench.kill()  # SIGKILL: the bench's own clean-up never runs
        bench.wait(10)
        deadline = time.monotonic() + 10
        while not ended(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ended(child)
    finally:
        bench.kill()
        bench.wait(10)
        bench.stdout.close()
        if child is not None and not ended(child):
            os.kill(child, signal.SIGKILL)  # (the failure's orphan)
