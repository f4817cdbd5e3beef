"""Fixed-bucket histograms for dispatcher tick lateness (Prometheus-friendly).

:meth:`LatencyHistogram.observe` is called from the real-time thread: it does a bisection over a
short tuple and increments Python ints, allocating nothing sizeable. Readers take
:meth:`LatencyHistogram.snapshot`, a consistent-enough copy (a tick observed during the copy may
be counted in ``count`` but not yet in a bucket; the error is one tick).
"""

from __future__ import annotations

import bisect
import itertools
import math
from typing import Any

__all__ = ["DEFAULT_LATENESS_BUCKETS", "LatencyHistogram"]

DEFAULT_LATENESS_BUCKETS: tuple[float, ...] = (
    5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 3e-4, 5e-4, 7.5e-4,
    1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1, 2.5e-1, 1.0,
)
"""Upper bounds [s] of the lateness buckets (an implicit ``+Inf`` bucket follows)."""


class LatencyHistogram:
    """Histogram of durations [s] in fixed buckets, plus sum, count and max.

    Args:
        bounds: increasing bucket upper bounds [s]; values above the last go to ``+Inf``.
    """

    def __init__(self, bounds: tuple[float, ...] = DEFAULT_LATENESS_BUCKETS) -> None:
        b = tuple(float(x) for x in bounds)
        if not b or any(not (x < y) for x, y in itertools.pairwise(b)) or b[0] <= 0.0:
            raise ValueError(f"bucket bounds must be positive and strictly increasing, got {bounds}")
        self.bounds = b
        self._counts = [0] * (len(b) + 1)
        self.count = 0
        self.sum = 0.0
        self.max = 0.0

    def observe(self, value: float) -> None:
        """Count one duration [s]; negative values (early) count as 0."""
        v = value if value > 0.0 else 0.0
        self._counts[bisect.bisect_left(self.bounds, v)] += 1
        self.count += 1
        self.sum += v
        if v > self.max:
            self.max = v

    def reset(self) -> None:
        """Forget every observation."""
        self._counts = [0] * (len(self.bounds) + 1)
        self.count = 0
        self.sum = 0.0
        self.max = 0.0

    def quantile(self, q: float, counts: list[int] | None = None) -> float:
        """Estimate of the ``q`` quantile [s] (``0 <= q <= 1``), linear within a bucket.

        Capped at the observed maximum, so an estimate never exceeds what was seen. ``nan`` if empty.
        """
        counts = list(self._counts) if counts is None else counts
        total = sum(counts)
        if total == 0:
            return math.nan
        rank = q * total
        acc = 0
        for i, c in enumerate(counts):
            if c and acc + c >= rank:
                lo = 0.0 if i == 0 else self.bounds[i - 1]
                hi = self.bounds[i] if i < len(self.bounds) else max(self.max, lo)
                est = lo + (hi - lo) * ((rank - acc) / c)
                return min(est, self.max)
            acc += c
        return self.max

    def snapshot(self) -> dict[str, Any]:
        """Prometheus-style copy: ``buckets`` (upper bounds [s], last ``inf``), cumulative ``counts``,
        ``sum`` [s], ``count``, ``max`` [s] and ``p50`` / ``p99`` estimates [s]."""
        counts = list(self._counts)
        cumulative = []
        acc = 0
        for c in counts:
            acc += c
            cumulative.append(acc)
        return {
            "buckets": [*self.bounds, math.inf],
            "counts": cumulative,
            "sum": self.sum,
            "count": acc,
            "max": self.max,
            "p50": self.quantile(0.5, counts),
            "p99": self.quantile(0.99, counts),
        }
