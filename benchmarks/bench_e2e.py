"""The end-to-end benchmark: the same code as ``wosplan bench e2e``.

Run: ``python benchmarks/bench_e2e.py [--seconds 5] [--quick] [--json] [--daemon subprocess|inprocess]``
(default ``subprocess``: the daemon in a child process, so the clients do not share its GIL).
"""

import sys

from wosplan.bench import e2e
from wosplan.bench._common import script_main

if __name__ == "__main__":
    sys.exit(script_main(e2e.add_parser, "e2e"))
