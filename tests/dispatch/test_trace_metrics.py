"""Trace ring buffer and lateness histogram."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from wosplan.dispatch.metrics import LatencyHistogram
from wosplan.dispatch.trace import TraceBuffer


def _row(k: int, dof: int = 2):
    ref = np.array([[k, -k], [10 * k, 0], [100 * k, 0], [0, 0]], dtype=float)[:, :dof]
    return k * 0.01, ref, np.array([k + 0.5, -k - 0.5])[:dof]


def test_trace_wraps_and_keeps_the_newest_rows_in_order():
    tb = TraceBuffer(2, control_hz=100.0, seconds=0.05)  # capacity 6
    assert tb.capacity == 6
    for k in range(20):
        tb.record(*_row(k))
    assert len(tb) == 6 and tb.total == 20
    a = tb.arrays()
    np.testing.assert_allclose(a["t"], np.arange(14, 20) * 0.01)
    np.testing.assert_allclose(a["q_ref"][:, 0], np.arange(14, 20))
    np.testing.assert_allclose(a["qd_ref"][:, 0], 10 * np.arange(14, 20))
    np.testing.assert_allclose(a["qdd_ref"][:, 0], 100 * np.arange(14, 20))
    np.testing.assert_allclose(a["q"][:, 0], np.arange(14, 20) + 0.5)


def test_trace_last_seconds_and_json_shape():
    tb = TraceBuffer(2, control_hz=100.0, seconds=60.0)
    for k in range(300):
        tb.record(*_row(k))
    body = tb.last(0.1)
    assert set(body) == {"t", "q_ref", "qd_ref", "qdd_ref", "q"}
    assert body["t"][0] == pytest.approx(2.89) and body["t"][-1] == pytest.approx(2.99)
    assert len(body["t"]) == 11 and len(body["q_ref"][0]) == 2
    assert len(tb.last(100.0)["t"]) == 300  # at most the buffer


def test_trace_reader_never_sees_torn_rows_while_writing():
    tb = TraceBuffer(2, control_hz=1000.0, seconds=0.05)
    stop = threading.Event()

    def writer():
        k = 0
        while not stop.is_set():
            tb.record(*_row(k))
            k += 1

    th = threading.Thread(target=writer)
    th.start()
    try:
        for _ in range(300):
            a = tb.arrays()
            k = np.round(a["t"] / 0.01)
            np.testing.assert_allclose(a["q_ref"][:, 0], k)
            np.testing.assert_allclose(a["q"][:, 0], k + 0.5)
            assert np.all(np.diff(k) == 1)
    finally:
        stop.set()
        th.join()


def test_histogram_counts_are_cumulative_with_sum_count_max():
    h = LatencyHistogram((1e-4, 1e-3, 1e-2))
    for v in [5e-5, 5e-5, 5e-4, 2e-3, 0.5, -1e-6]:
        h.observe(v)
    s = h.snapshot()
    assert s["buckets"] == [1e-4, 1e-3, 1e-2, math.inf]
    assert s["counts"] == [3, 4, 5, 6]  # -1e-6 counts as 0
    assert s["count"] == 6 and s["sum"] == pytest.approx(5e-5 + 5e-5 + 5e-4 + 2e-3 + 0.5)
    assert s["max"] == 0.5


def test_histogram_quantiles_interpolate_and_are_capped_by_max():
    h = LatencyHistogram((1e-4, 1e-3))
    for _ in range(99):
        h.observe(5e-5)
    h.observe(4e-4)
    assert h.quantile(0.5) == pytest.approx(0.5 / 0.99 * 1e-4, rel=1e-6)
    assert h.quantile(1.0) == pytest.approx(4e-4)  # capped at the observed max, not the bucket edge
    assert 0 < h.quantile(0.99) <= 1e-4
    h.reset()
    assert math.isnan(h.quantile(0.5)) and h.snapshot()["count"] == 0


def test_histogram_rejects_bad_bounds():
    with pytest.raises(ValueError):
        LatencyHistogram((1e-3, 1e-4))
