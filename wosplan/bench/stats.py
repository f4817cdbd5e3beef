"""Summary statistics and a text histogram for benchmark timings.

All functions take durations in milliseconds and return plain Python floats (JSON-ready).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from wosplan.errors import ValidationError

__all__ = ["PERCENTILES", "format_summary", "histogram_text", "summarize", "summary_header"]

#: The percentiles every summary reports.
PERCENTILES = (50, 90, 99)


def summarize(values_ms: Sequence[float] | np.ndarray) -> dict[str, float]:
    """``{"n", "min_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms"}`` of timings [ms].

    Raises :class:`ValidationError` for an empty or non-finite sample.
    """
    v = np.asarray(values_ms, dtype=float).reshape(-1)
    if v.size == 0:
        raise ValidationError("cannot summarise an empty sample", field="samples")
    if not np.all(np.isfinite(v)):
        raise ValidationError("timings must be finite", field="samples")
    out: dict[str, float] = {"n": int(v.size), "min_ms": float(v.min())}
    for p in PERCENTILES:
        out[f"p{p}_ms"] = float(np.percentile(v, p))
    out["max_ms"] = float(v.max())
    out["mean_ms"] = float(v.mean())
    return out


def format_summary(name: str, s: dict[str, float], width: int = 22) -> str:
    """One aligned text line: ``name  min  p50  p90  p99  max`` [ms]."""
    cols = "  ".join(f"{s[k]:9.3f}" for k in ("min_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms"))
    return f"{name:<{width}s}{cols}"


def summary_header(width: int = 22) -> str:
    """The header line matching :func:`format_summary`."""
    cols = "  ".join(f"{k:>9s}" for k in ("min ms", "p50 ms", "p90 ms", "p99 ms", "max ms"))
    return f"{'':<{width}s}{cols}"


def histogram_text(values_ms: Sequence[float] | np.ndarray, bins: int = 20, width: int = 50) -> str:
    """A text histogram of timings [ms]: one line per bin, ``[lo, hi) count bar``.

    Bins span the 0th to 99th percentile (the slowest 1 % share one overflow line), so a few
    outliers do not squash the body of the distribution.
    """
    v = np.asarray(values_ms, dtype=float).reshape(-1)
    if v.size == 0:
        return "(no samples)"
    lo, hi = float(v.min()), float(np.percentile(v, 99))
    if hi <= lo:
        hi = lo + max(abs(lo) * 1e-3, 1e-6)
    edges = np.linspace(lo, hi, bins + 1)
    counts, _ = np.histogram(np.clip(v, lo, hi), edges)
    over = int((v > hi).sum())
    counts[-1] -= over  # clipped overflow is shown on its own line
    top = max(int(counts.max()), over, 1)
    lines = []
    for i, c in enumerate(counts):
        bar = "#" * round(width * int(c) / top)
        lines.append(f"{edges[i]:9.3f} - {edges[i + 1]:9.3f} ms {int(c):6d} {bar}")
    if over:
        lines.append(f"{'> ' + format(hi, '.3f'):>21s} ms {over:6d} {'#' * round(width * over / top)}")
    return "\n".join(lines)
