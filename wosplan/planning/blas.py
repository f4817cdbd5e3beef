"""One BLAS thread for the planner's small matrices.

numpy and scipy each load an OpenBLAS with a thread pool of its own. The planner alternates
between them (numpy products, scipy's LAPACK factorisations and triangular solves) on matrices of
at most a few hundred rows, where threads only add hand-offs, and on a 2-core machine the two
pools' spinning threads take the cores from each other and from the daemon's own threads.
Measured: 100 binding FR3 requests, median of 3 runs, p50 2.0 -> 1.77 ms and p99
6.4 -> 3.3 ms with one thread per pool. The daemon (:class:`~wosplan.service.cell.CellService`),
its physics process and ``wosplan bench qp`` call :func:`limit_blas_threads`; a library user of
:class:`~wosplan.planning.Planner` may call it too (it changes a process-wide setting).
"""

from __future__ import annotations

import logging

__all__ = ["limit_blas_threads"]

log = logging.getLogger("wosplan.planning")


def limit_blas_threads(threads: int = 1) -> bool:
    """Limit every BLAS library loaded in this process (numpy's and scipy's OpenBLAS, MKL, ...) to
    ``threads`` threads, for the rest of the process. Returns whether it could (it needs
    ``threadpoolctl``, a dependency; without it nothing changes and a warning is logged)."""
    import numpy  # noqa: F401 - load both BLAS libraries first: only loaded ones are limited
    import scipy.linalg  # noqa: F401

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        log.warning("threadpoolctl is not installed: BLAS keeps its default thread count")
        return False
    threadpool_limits(limits=threads, user_api="blas")
    return True
