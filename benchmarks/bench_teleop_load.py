"""FR3 teleop streams on a loaded machine, with one client stall each: :mod:`wosplan.bench.teleop_load`.

Run: ``python benchmarks/bench_teleop_load.py [--hogs 2] [--busy-ms 30] [--period-ms 50] [--stall 0.3]
[--seconds 5] [--reps 2] [--json]``
"""

import sys

from wosplan.bench.teleop_load import main

if __name__ == "__main__":
    sys.exit(main())
