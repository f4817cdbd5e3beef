"""``wosplan bench teleop``: its helpers, and the lockstep figure (a PNG and finite figures).

No timing assertions: the realtime figures are reported, never asserted.
"""

from __future__ import annotations

import json
import math

import numpy as np

from wosplan.bench import teleop
from wosplan.bench.teleop_path import buffer_times, operator_pose
from wosplan.cli.main import main as wosplan_main


def test_qdd_step_is_the_largest_tick_to_tick_change_in_the_window() -> None:
    t = np.arange(10) * 0.01
    qdd = np.zeros((10, 2))
    qdd[5, 1] = 0.7  # a spike inside the window
    qdd[9, 0] = 5.0  # a larger one after it
    assert teleop.qdd_step(t, qdd, 0.0, 0.075) == 0.7
    assert teleop.qdd_step(t, qdd, 0.0, 0.1) == 5.0
    assert math.isnan(teleop.qdd_step(t, qdd, 0.5, 0.6))


def test_best_lag_recovers_a_shifted_operator_path() -> None:
    home = [0.3, 0.0, 0.5, math.pi, 0.0, 0.0]
    t = np.arange(2.0, 4.0, 0.01)
    P = np.array([operator_pose(home, x - 0.215)[:3] for x in t])
    lag, err = teleop.best_lag(t, P, home, 0.0, (2.0, 4.0))
    assert abs(lag - 0.215) < 0.003 and err < 1e-3
    # a stream shorter than its ease-in: samples before the window only, and a window that ends
    # before it starts (e2e --seconds 1) give no lag rather than an error
    assert all(math.isnan(x) for x in teleop.best_lag(t, P, home, 0.0, (4.5, 5.0)))
    assert all(math.isnan(x) for x in teleop.best_lag(t, P, home, 0.0, (3.9, 3.8)))


def test_buffers_share_their_samples_bit_for_bit() -> None:
    a, b = buffer_times(7, 25.0, 0.04), buffer_times(8, 25.0, 0.04)
    assert a[1:].tobytes() == b[:-1].tobytes()
    # at 50 Hz with a 0.04 s buffer a sample is taken every other request (the paper's loop)
    assert buffer_times(8, 50.0, 0.04).tobytes() == buffer_times(9, 50.0, 0.04).tobytes()


def test_figure_command_writes_a_png_of_both_timings(tmp_path, capsys) -> None:
    out = tmp_path / "qdd.png"
    assert wosplan_main(["bench", "teleop", "--figure", str(out), "--seconds", "3", "--json"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    figs = json.loads(capsys.readouterr().out)
    assert set(figs) == {"grid", "paper"}
    for f in figs.values():
        assert f["requests"] == 75 and f["refused"] == 0
        assert math.isfinite(f["lag_ms"]) and math.isfinite(f["qdd_step"]) and f["qdd_step"] > 0


def test_a_quick_stream_shows_its_steady_figures_as_not_available() -> None:
    """e2e --quick streams 1 s, which ends before the steady part (lag, path error, qdd step)."""
    t0, seconds = 10.0, 1.0
    t = t0 + np.arange(0.0, seconds + 0.3, 0.01)
    trace = {"t": t, "q_ref": np.zeros((t.size, 7)), "qdd_ref": np.zeros((t.size, 7))}
    reply = {"ok": True, "result": {"plan": {"applied": "none", "durations": [0.04] * teleop.N},
                                    "timing": {"plan_ms": 0.2, "plan_cpu_ms": 0.1}}}  # fmt: skip
    home = [0.3, 0.0, 0.5, math.pi, 0.0, 0.0]
    f = teleop.stream_figures([reply] * 25, trace, lambda q: q[:3], home, t0, t0 + seconds)
    assert all(math.isnan(f[k]) for k in ("lag_ms", "path_error_mm", "qdd_step"))
    ws = {"n": 25, "min_ms": 0.1, "p50_ms": 0.2, "p90_ms": 0.3, "p99_ms": 0.4, "max_ms": 0.4, "mean_ms": 0.2}
    f.update(reply=ws, structure_hits=1.0, ik_hits=1.0)
    r = {"machine": {"cpu": "cpu", "cores": 4}, "seconds": seconds, "floor": {"25": ws},
         "streams": {"grid 25hz durations": f}}  # fmt: skip
    r["targets"] = teleop._targets(r)
    assert r["targets"]["grid 25hz durations"]["lag"] is None
    text = teleop.format_text(r)
    assert "nan" not in text
    row = next(line for line in text.splitlines() if "grid 25hz durations" in line and "targets" not in line)
    assert row.split().count("n/a") == 3
    assert "steady part, from 1.5 s in; a 1 s stream ends before it" in text
    assert "targets grid 25hz durations: the rest met; not measured lag, path_error" in text
