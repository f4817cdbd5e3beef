"""One BLAS thread for the planner (wosplan/planning/blas.py): every loaded BLAS is limited."""

from __future__ import annotations

import pytest

from wosplan.planning import limit_blas_threads


def test_limit_blas_threads_limits_numpy_and_scipy_blas() -> None:
    threadpoolctl = pytest.importorskip("threadpoolctl")
    assert limit_blas_threads(1) is True
    blas = [i for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
    assert blas, "numpy and scipy load at least one BLAS"
    assert all(i["num_threads"] == 1 for i in blas), blas
