"""A full collection of the daemon's heap, frozen against unfrozen: ``python benchmarks/bench_heap.py``
runs :mod:`wosplan.bench.heap` (the same as ``python -m wosplan.bench.heap``; see its docstring)."""

from wosplan.bench.heap import main

if __name__ == "__main__":
    raise SystemExit(main())
