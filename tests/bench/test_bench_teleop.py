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
