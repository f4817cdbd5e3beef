"""Warm against cold request steps: ``python benchmarks/bench_cold.py`` runs :mod:`wosplan.bench.cold`
(the same as ``python -m wosplan.bench.cold``; see its docstring)."""

from wosplan.bench.cold import main

if __name__ == "__main__":
    raise SystemExit(main())
