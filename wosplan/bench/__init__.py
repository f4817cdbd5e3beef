"""Benchmarks behind ``wosplan bench`` (the benchmark CLI, also for embedded boards).

Sub-commands are the modules listed in :data:`wosplan.bench.cli.MODULES`; what they share
(summaries, a spawned daemon, ``/metrics``, ``/proc``, the machine) is :mod:`wosplan.bench._common`.
``wosplan bench report`` writes ``docs/benchmarks.md``. Timing never fails anything: these measure
and report. ``benchmarks/`` holds the same as scripts.
"""

__all__: list[str] = []
