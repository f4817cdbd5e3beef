"""Helpers shared by the reliability tests (a uniquely named module, not ``conftest``): the log
guard and a check that a dispatched stream stayed within its robot's limits."""

from __future__ import annotations

import logging
import threading
from typing import Any

from server_util import Served

from wosplan.bench.floor import bare_loop
from wosplan.bench.soak import LIMIT_TOL, check_trace, within_limits


class LogGuard(logging.Handler):
    """Collects ERROR (and worse) records and uncaught thread exceptions while installed."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []
        self.thread_errors: list[str] = []
        self.expected: list[str] = []
        self.expected_tracebacks: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def expect(self, text: str) -> None:
        """Allow ERROR records whose message contains ``text`` (and no traceback)."""
        self.expected.append(text)

    def expect_traceback(self, text: str) -> None:
        """Allow ERROR records with a traceback whose message contains ``text`` (a known bug)."""
        self.expected_tracebacks.append(text)

    def _allowed(self, r: logging.LogRecord) -> bool:
        allow = self.expected_tracebacks if r.exc_info else self.expected
        return any(e in r.getMessage() for e in allow)

    def unexpected(self) -> list[str]:
        bad = [
            f"{r.name}: {r.getMessage()}" + (" (with traceback)" if r.exc_info else "")
            for r in self.records
            # websockets.client is the tests' own client library (e.g. an abrupt drop on purpose),
            # not the daemon
            if not self._allowed(r) and not r.name.startswith("websockets.client")
        ]
        return bad + self.thread_errors


def assert_within_limits(
    served: Served, robot: str, since: float, breaks: tuple[float, ...] = (), a_tol: float = LIMIT_TOL
) -> dict:
    """The dispatched stream of ``robot`` since robot time ``since`` stays within its configured
    position, velocity, acceleration (relative ``a_tol``) and (FR3) jerk limits, with the
    tolerances of :func:`wosplan.bench.soak.within_limits`; returns the :func:`check_trace` figures."""
    cfg = served.cell.robot(robot).config
    tr = served.trace(robot, last=60.0)
    sel = tr["t"] >= since
    fig = check_trace({k: v[sel] for k, v in tr.items()}, cfg.limits, cfg.control_hz, breaks=breaks)
    assert fig["rows"] > 0
    assert within_limits(fig, a_tol), (robot, fig)
    return fig


class FloorThread:
    """A bare fixed-rate loop (:func:`wosplan.bench.floor.bare_loop`, the dispatchers' wait and
    missed-tick rule) in a thread of this process while the block runs: the floor of a realtime
    test's tick figures, sharing the in-process daemon's GIL and the machine. ``figures`` holds its
    result afterwards, ``missed_share`` its missed ticks as a share of those due."""

    def __init__(self, hz: float = 100.0) -> None:
        self.hz = hz
        self.figures: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="floor", daemon=True)

    def _run(self) -> None:
        self.figures.update(bare_loop(self.hz, stop=self._stop))

    def __enter__(self) -> FloorThread:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10)

    @property
    def missed_share(self) -> float:
        kept, missed = self.figures["ticks"], self.figures["missed_ticks"]
        return missed / max(1, kept + missed)
