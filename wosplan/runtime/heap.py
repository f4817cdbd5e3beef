"""The garbage collector under a real-time daemon: the start-up heap frozen, every pause timed.

A collection holds the GIL from start to end, so it stalls every Python thread at once: the
dispatchers, a driver's own control loop (libfranka's 1 kHz), the event loop. A full collection
walks every tracked object, and a daemon's start-up leaves about a hundred thousand of them (the
imports, the robot models, the QP structures it builds, the app). :func:`freeze_startup_heap`
moves them into the collector's permanent generation (:func:`gc.freeze`), so a later full
collection walks only what was made since. :class:`GcPauses` times every collection, by
generation, for ``/metrics``.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass
from typing import Any

from wosplan.dispatch.metrics import LatencyHistogram

__all__ = ["GC_PAUSE_BUCKETS", "FrozenHeap", "GcPauses", "freeze_startup_heap"]

GC_PAUSE_BUCKETS: tuple[float, ...] = (5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, 0.25)
"""Upper bounds [s] of the pause buckets (an implicit ``+Inf`` bucket follows)."""


@dataclass(frozen=True)
class FrozenHeap:
    """What :func:`freeze_startup_heap` did: ``frozen`` objects now in the permanent generation,
    ``collected`` unreachable ones freed first, and that full collection's pause [s]."""

    frozen: int
    collected: int
    pause_s: float


def freeze_startup_heap() -> FrozenHeap:
    """One full collection (what start-up left unreachable is freed, not kept forever), then every
    object still alive into the permanent generation. Call once, when start-up is done and before
    the real-time threads run: the collection itself is the longest pause the daemon will see."""
    t0 = time.perf_counter()
    collected = gc.collect()
    pause = time.perf_counter() - t0
    gc.freeze()
    return FrozenHeap(gc.get_freeze_count(), collected, pause)


class GcPauses:
    """Every collection's pause [s], by generation (0, 1, 2), from :data:`gc.callbacks`.

    The callback runs in whichever thread triggered the collection; no other collection starts
    until that one's callbacks have run, so one start time suffices. A pause is timed from the
    first callback to the last: other callbacks (which may let other threads run) count in it. It
    allocates nothing sizeable (:meth:`LatencyHistogram.observe`).
    """

    def __init__(self) -> None:
        self.pauses = tuple(LatencyHistogram(GC_PAUSE_BUCKETS) for _ in range(3))
        self._t0: float | None = None
        self._installed = False

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        elif self._t0 is not None:  # (installed between a collection's start and stop: not timed)
            self.pauses[info["generation"]].observe(time.perf_counter() - self._t0)
            self._t0 = None

    def install(self) -> None:
        """Start timing (idempotent)."""
        if not self._installed:
            gc.callbacks.append(self._callback)
            self._installed = True

    def uninstall(self) -> None:
        """Stop timing (idempotent)."""
        if self._installed:
            gc.callbacks.remove(self._callback)
            self._installed = False

    def snapshot(self) -> dict[str, Any]:
        """``{"pauses": {generation: histogram snapshot}, "frozen": objects in the permanent
        generation}``."""
        return {
            "pauses": {g: h.snapshot() for g, h in enumerate(self.pauses)},
            "frozen": gc.get_freeze_count(),
        }
