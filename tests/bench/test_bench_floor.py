"""The machine-floor loop: the dispatchers' missed-tick rule, its bounds, and the child process."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from wosplan.bench.floor import READY, FloorProbe, bare_loop
from wosplan.errors import ValidationError


class _StallingClock:
    """A simulated clock: each sleep ends on time, except those listed, which end ``extra`` [s] late."""

    def __init__(self, stalls: dict[int, float]) -> None:
        self.t = 0.0
        self.calls = 0
        self.stalls = stalls

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float, spin=None) -> None:
        self.t = max(self.t, t) + self.stalls.get(self.calls, 0.0)
        self.calls += 1


def test_a_wake_up_a_period_or_more_late_counts_the_skipped_ticks_like_a_dispatcher() -> None:
    # 100 Hz for 1 s: sleep 10 wakes 35 ms late (3 deadlines passed: skipped), sleep 20 wakes 4 ms late
    clock = _StallingClock({10: 0.035, 20: 0.004})
    r = bare_loop(100.0, seconds=1.0, clock=clock)
    assert r["missed_ticks"] == 3
    assert r["ticks"] + r["missed_ticks"] == pytest.approx(100, abs=1)
    assert r["lateness_max_ms"] == pytest.approx(5.0, abs=1e-6)  # 35 ms late = 3 skipped + 5 ms
    assert r["lateness_p50_ms"] == pytest.approx(0.0, abs=1e-9)


def test_no_stall_no_missed_tick() -> None:
    r = bare_loop(200.0, seconds=0.5, clock=_StallingClock({}))
    assert r["missed_ticks"] == 0 and r["lateness_max_ms"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("hz", [0.0, -5.0, float("nan"), float("inf")])
def test_bad_rate_is_refused(hz: float) -> None:
    with pytest.raises(ValidationError, match="hz"):
        bare_loop(hz, seconds=0.1)


def test_it_needs_an_end() -> None:
    with pytest.raises(ValidationError, match="seconds or a stop"):
        bare_loop(100.0)


def test_real_clock_keeps_the_rate() -> None:
    t0 = time.perf_counter()
    r = bare_loop(100.0, seconds=0.3)
    elapsed = time.perf_counter() - t0
    # every deadline up to the end is kept or counted missed (a stalled last wake adds skipped ones)
    assert 25 <= r["ticks"] + r["missed_ticks"] <= elapsed * 100.0 + 2
    assert r["lateness_p50_ms"] >= 0.0


def test_probe_runs_in_its_own_process_until_finished() -> None:
    probe = FloorProbe(100.0)
    proc = probe._proc
    assert proc is not None and proc.poll() is None  # running
    time.sleep(0.1)  # the constructor returned once the loop runs: it has ticks at once
    r = probe.finish()
    assert r is not None and r["control_hz"] == 100.0 and r["ticks"] > 0
    assert proc.returncode == 0


def test_module_cli_prints_one_json_line() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "wosplan.bench.floor", "--hz", "50", "--seconds", "0.2"],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    ready, line = out.splitlines()
    assert ready == READY
    r = json.loads(line)
    assert r["control_hz"] == 50.0 and r["ticks"] + r["missed_ticks"] >= 8


def test_no_tick_before_the_end_gives_no_lateness() -> None:
    r = bare_loop(100.0, seconds=0.0, clock=_StallingClock({}))
    assert r["ticks"] == 0 and r["lateness_p50_ms"] is None and r["lateness_max_ms"] is None


def test_a_probe_that_cannot_start_answers_none(monkeypatch) -> None:
    import wosplan.bench.floor as floor

    def refuse(*a, **k):
        raise OSError("no spawning here")

    monkeypatch.setattr(floor.subprocess, "Popen", refuse)
    assert FloorProbe(100.0).finish() is None


def test_close_stops_the_child_without_figures() -> None:
    probe = FloorProbe(100.0)
    proc = probe._proc
    assert proc is not None and proc.poll() is None
    probe.close()
    assert proc.poll() is not None and probe.finish() is None
    probe.close()  # idempotent
