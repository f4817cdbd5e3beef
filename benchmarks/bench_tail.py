"""The tail benchmark: the same code as ``wosplan bench tail``.

Run: ``python benchmarks/bench_tail.py [--speeds 0.1 0.5 1] [--json]``.
"""

import sys

from wosplan.bench import tail
from wosplan.bench._common import script_main

if __name__ == "__main__":
    sys.exit(script_main(tail.add_parser, "tail"))
