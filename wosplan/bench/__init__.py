"""Benchmarks behind ``wosplan bench``: ``qp`` (the paper's Fig. 4 timing) and, when installed, ``e2e``.

Timing never fails anything: these measure and report. See ``benchmarks/`` for the scripts.
"""

__all__: list[str] = []
