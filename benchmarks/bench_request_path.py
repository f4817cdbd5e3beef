"""Where a streamed request's reply time goes: :mod:`wosplan.bench.request_path`.

Run: ``python benchmarks/bench_request_path.py [--rate 25] [--form durations|times] [--seconds 5] [--json]``
"""

import sys

from wosplan.bench.request_path import main

if __name__ == "__main__":
    sys.exit(main())
