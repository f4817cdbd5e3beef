"""The machine's floor for tick figures: a bare fixed-rate loop with nothing else in it.

A dispatcher's lateness and missed ticks mix what wosplan does with what the machine allows (a
shared VM halts idle vCPUs and can stall for more than a period). :func:`bare_loop` times the same
wait a dispatcher does (``RealtimeClock.sleep_until`` with the dispatchers' adaptive spin, and
their rule that a tick more than one period late is missed), with no wosplan work, no GIL
sharing and no load of its own. :class:`FloorProbe` runs it in a process of its own for as long as
a benchmark scenario runs, so the scenario's tick figures come with the floor measured in the same
window (``wosplan bench e2e``; ``benchmarks/bench_dispatch.py``).

``python -m wosplan.bench.floor [--hz 100] [--seconds S]`` prints :data:`READY`, then the figures as one
JSON line; without ``--seconds`` it runs until its standard input closes.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import threading
from typing import Any

import numpy as np

from wosplan.dispatch.clock import RealtimeClock
from wosplan.dispatch.dispatcher import catch_up, realtime_spin
from wosplan.errors import ValidationError

__all__ = ["READY", "FloorProbe", "bare_loop"]

#: The child's first line, once its loop is about to start (the figures follow as one JSON line).
READY = "floor-ready"


def bare_loop(
    hz: float,
    seconds: float | None = None,
    stop: threading.Event | None = None,
    clock: RealtimeClock | None = None,
) -> dict[str, Any]:
    """Run a bare loop at ``hz`` [Hz] for ``seconds`` [s] (or until ``stop`` is set), on ``clock``
    (default: a new :class:`~wosplan.dispatch.clock.RealtimeClock`).

    Returns ``control_hz``, ``ticks`` (deadlines kept), ``missed_ticks`` (deadlines skipped because
    the loop woke a period or more late, as a dispatcher counts them), and the lateness of the kept
    ticks ``lateness_p50_ms`` / ``lateness_p99_ms`` / ``lateness_max_ms`` [ms].
    """
    if not (hz > 0 and math.isfinite(hz)):
        raise ValidationError(f"hz must be a positive number [Hz], got {hz}", field="hz", value=hz)
    if seconds is None and stop is None:
        raise ValidationError("give seconds or a stop event", field="seconds")
    if clock is None:
        clock = RealtimeClock()
    period = 1.0 / hz
    spin = realtime_spin(clock, period)
    k = math.ceil(clock.now() * hz) + 1
    end = math.inf if seconds is None else clock.now() + seconds
    late: list[float] = []
    missed = 0
    while clock.now() < end and not (stop is not None and stop.is_set()):
        clock.sleep_until(k / hz, spin)
        k, d, skip = catch_up(clock.now(), k, hz, period)
        missed += skip
        late.append(d)
        k += 1
    ms = np.array(late) * 1e3
    return {
        "control_hz": hz,
        "ticks": len(late),
        "missed_ticks": missed,
        "lateness_p50_ms": float(np.percentile(ms, 50)) if late else None,
        "lateness_p99_ms": float(np.percentile(ms, 99)) if late else None,
        "lateness_max_ms": float(ms.max()) if late else None,
    }


class FloorProbe:
    """:func:`bare_loop` in a child process, from construction until :meth:`finish`.

    hz: the loop's rate [Hz] (the dispatchers'). The constructor returns once the child's loop
    runs (or failed to start: then :meth:`finish` answers None). The child stops when its standard
    input closes, so it never outlives the benchmark; :meth:`close` stops it early. Its spin adds a
    little load of its own (up to 0.5 ms per period, as a dispatcher's).
    """

    def __init__(self, hz: float = 100.0, start_timeout: float = 20.0) -> None:
        self.hz = hz
        self._proc: subprocess.Popen[str] | None = None
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "wosplan.bench.floor", "--hz", repr(float(hz))],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
        except OSError:  # no spawning here: no floor (finish() answers None)
            return
        # wait until the loop runs, so that the figures cover the whole window that follows
        ready = threading.Event()
        first: list[str] = []
        stdout = self._proc.stdout

        def read_first() -> None:
            first.append(stdout.readline() if stdout is not None else "")
            ready.set()

        threading.Thread(target=read_first, name="floor-ready", daemon=True).start()
        if not ready.wait(start_timeout) or first[0].strip() != READY:
            self._proc.kill()
            self._proc.communicate()
            self._proc = None

    def close(self) -> None:
        """Stop the child without figures (a scenario failed); idempotent."""
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.communicate()

    def finish(self, timeout: float = 10.0) -> dict[str, Any] | None:
        """Stop the loop; its figures, or None if the child did not run (not the bench's failure)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return None
        try:
            out, _ = proc.communicate(input="", timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            return None
        if proc.returncode != 0:
            return None
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m wosplan.bench.floor", description=__doc__.splitlines()[0])
    p.add_argument("--hz", type=float, default=100.0, help="loop rate [Hz] (default 100)")
    p.add_argument("--seconds", type=float, help="run this long [s] (default: until stdin closes)")
    args = p.parse_args(argv)
    stop = None
    if args.seconds is None:
        stop = threading.Event()

        def wait_eof() -> None:
            sys.stdin.read()
            stop.set()  # type: ignore[union-attr]

        threading.Thread(target=wait_eof, name="floor-stdin", daemon=True).start()
    print(READY, flush=True)
    print(json.dumps(bare_loop(args.hz, args.seconds, stop)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
