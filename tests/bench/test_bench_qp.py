"""Smoke tests of the benchmarks: a handful of samples, the output parses, the figures are positive.

No timing assertions: timing never fails CI.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wosplan.bench._common import histogram_text, summarize
from wosplan.bench.qp import WARMUP
from wosplan.cli.main import main as wosplan_main
from wosplan.planning.baseline import PaperBaselinePlanner
from wosplan.planning.limits import JointLimits
from wosplan.planning.planner import Planner

REPO = Path(__file__).resolve().parents[2]


def test_bench_qp_json_has_every_figure(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    plot = tmp_path / "fig4.png"
    code = wosplan_main(
        ["bench", "qp", "--samples", "5", "--ruckig-samples", "5", "--binding-samples", "3", "--json",
         "--plot", str(plot)]
    )
    assert code == 0
    r = json.loads(capsys.readouterr().out)
    assert r["samples"] == 5
    for key in ("p50_ms", "p99_ms", "max_ms", "baseline_p50_ms", "speedup_p50"):
        assert r[key] > 0, key
    assert r["min_ms"] <= r["p50_ms"] <= r["p99_ms"] <= r["max_ms"]
    for block in ("plan", "qp", "ik", "request", "baseline"):
        assert r[block]["n"] == 5 and r[block]["p50_ms"] > 0
    assert sum(r["path_counts"].values()) == 5
    assert set(r["path_counts"]) <= {"fast", "qp", "mixed"}
    bd = r["binding"]
    assert bd["samples"] == 3
    for block in ("active-set", "osqp", "refused", "median of runs"):
        assert bd[block]["n"] == 3 and bd[block]["p50_ms"] > 0, block
    # the cases are built so that a limit binds and the QP is feasible; 5 % faster it is not
    assert bd["active-set"]["found"] == 3 and bd["osqp"]["found"] == 3 and bd["refused"]["refused"] == 3
    assert bd["default"] == "osqp"
    # each solver settled the binding joints itself (a joint OSQP gave up on would say active-set)
    assert bd["active-set"]["joint_paths"].get("active-set", 0) >= 3
    assert bd["osqp"]["joint_paths"].get("osqp", 0) >= 3
    assert r["waypoint_error_max"] >= 0 and r["baseline_waypoint_error_max"] > 0
    # the fixed-duration stream builds one structure; the new-durations stream one per request
    assert r["cache_misses"] == 1
    nd = r["new_durations"]
    assert nd["plan"]["n"] == 5 and nd["cache_misses"] == 5 + WARMUP  # the warm-up requests too
    # the targets' figure: the requests where no limit bound (a subset of all of them)
    assert 0 <= nd["unbound"] <= 5
    if nd["unbound"]:
        assert nd["plan_unbound"]["n"] == nd["unbound"]
        assert nd["plan"]["min_ms"] <= nd["plan_unbound"]["min_ms"]
        assert nd["plan_unbound"]["max_ms"] <= nd["plan"]["max_ms"]
        t = next(t for t in r["targets"] if t["name"] == "new durations, no limit binds, p50")
        assert t["measured_ms"] == nd["plan_unbound"]["p50_ms"]
        assert f"{nd['unbound']} of 5 requests" in t["note"]
    # every target is reported against this run's figure, with whether it was met
    names = {t["name"] for t in r["targets"]}
    assert {"durations seen before, p50", "new durations, no limit binds, p99", "limits bind, p99"} <= names
    for t in r["targets"]:
        assert t["met"] == (t["measured_ms"] <= t["goal_ms"]), t
    m = r["machine"]
    assert m["cpu"] and m["cores"] >= 1 and m["python"] and m["numpy"] and m["osqp"]
    rk = r["ruckig"]
    pytest.importorskip("ruckig")
    assert rk is not None and rk["dof"] == 6
    for key in ("ruckig_p50_ms", "ours_p50_ms", "ratio_p50", "ours_cached_p50_ms"):
        assert rk[key] > 0, key
    assert plot.stat().st_size > 0


def test_bench_qp_text_and_script(capsys: pytest.CaptureFixture[str]) -> None:
    assert wosplan_main(["bench", "qp", "--samples", "3", "--ruckig-samples", "0", "--binding-samples", "2",
                         "--robot", "fr3"]) == 0
    out = capsys.readouterr().out
    assert "fr3 (7 joints)" in out and "paper baseline" in out and "ruckig: not" in out
    assert "binding limits: 2 requests" in out and "osqp (default)" in out and "active-set" in out
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks/bench_qp.py"), "--samples", "3", "--ruckig-samples", "0",
         "--binding-samples", "0", "--json"],
        capture_output=True, text=True, timeout=120, check=True,
    )
    r = json.loads(proc.stdout)
    assert r["p50_ms"] > 0 and r["ruckig"] is None and r["binding"] is None


def test_bench_qp_unknown_robot_is_a_clean_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert wosplan_main(["bench", "qp", "--samples", "2", "--binding-samples", "0", "--robot", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_trajectory_eval_bench_output_parses() -> None:
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks/bench_trajectory_eval.py"), "--n", "2000", "--json"],
        capture_output=True, text=True, timeout=120, check=True,
    )
    r = json.loads(proc.stdout)
    assert r["n"] == 2000 and 0 < r["p50_us"] <= r["p99_us"] <= r["max_us"]


def test_cold_bench_output_parses() -> None:
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks/bench_cold.py"), "--samples", "4", "--json"],
        capture_output=True, text=True, timeout=120, check=True,
    )
    r = json.loads(proc.stdout)
    assert r["robot"] == "fr3" and set(r["p50_ms"]) == {"0", "1", "5", "20", "40"}
    assert r["ratio_to_warm"]["0"] == 1.0
    for row in r["p50_ms"].values():
        assert all(row[k] > 0 for k in ("validate", "ik", "plan"))
        # the median of per-request totals is at least each step's median (totals dominate steps)
        assert row["total"] >= max(row[k] for k in ("validate", "ik", "plan"))


def test_cold_probe_needs_its_warm_row_first() -> None:
    from wosplan.bench import cold
    from wosplan.errors import UnknownRobotError, ValidationError

    with pytest.raises(ValidationError, match="start with 0"):
        cold.run("fr3", 2, sleeps_ms=(40.0,))
    with pytest.raises(UnknownRobotError, match="nope"):
        cold.run("nope", 2)
    with pytest.raises(ValidationError, match="increase strictly"):
        cold.run("fr3", 2, sleeps_ms=(0.0, 5.0, 5.0))
    with pytest.raises(ValidationError, match="samples"):
        cold.run("fr3", 0)
    r = cold.run("ur5", 3, sleeps_ms=(0.0, 5.0))
    assert set(r["p50_ms"]) == {"0", "5"} and r["ratio_to_warm"]["0"] == 1.0
    assert "none (warm)" in cold.format_text(r) and "5 ms" in cold.format_text(r)


def test_stats_summary_and_histogram() -> None:
    s = summarize([1.0, 2.0, 3.0, 4.0, 100.0])
    assert s["min_ms"] == 1.0 and s["max_ms"] == 100.0 and s["p50_ms"] == 3.0
    text = histogram_text([1.0, 2.0, 3.0, 4.0, 100.0], bins=4)
    assert len(text.splitlines()) == 5  # 4 bins and the overflow line
    assert sum(int(line.split("ms")[1].split()[0]) for line in text.splitlines()) == 5


def test_paper_baseline_meets_its_equalities_on_a_gentle_problem() -> None:
    lim = JointLimits(np.full(2, -3.0), np.full(2, 3.0), np.full(2, 2.0), np.full(2, 10.0))
    W = np.array([[0.1, -0.1], [0.2, 0.0]])
    D = np.array([0.5, 0.5])
    init = np.zeros((3, 2))
    sol = PaperBaselinePlanner(lim, degree=5, control_hz=100.0).plan(init, W, D)
    assert sol.coeffs.shape == (2, 6, 2)
    assert sol.waypoint_error(W) < 1e-2  # OSQP default tolerance
    ours = Planner(lim, degree=5, control_hz=100.0, cost="sampled").plan(init, W, D).trajectory
    t = np.linspace(0.0, 1.0, 21)
    np.testing.assert_allclose(sol.position(t), ours.sample(t)[:, 0], atol=1e-2)
