"""Soak / load benchmark of a running or spawned daemon: a thin wrapper of ``wosplan.bench.soak``.

python benchmarks/soak.py --seconds 600 [--json] [--url http://127.0.0.1:PORT]
"""

from __future__ import annotations

import sys

from wosplan.bench.soak import main

if __name__ == "__main__":
    sys.exit(main())
