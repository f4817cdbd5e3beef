"""The QP benchmark (the paper's Fig. 4): the same code as ``wosplan bench qp``.

Run: ``python benchmarks/bench_qp.py [--robot ur5] [--samples 400] [--json] [--plot fig4.png]``.
"""

import sys

from wosplan.bench import qp
from wosplan.bench._common import script_main

if __name__ == "__main__":
    sys.exit(script_main(qp.add_parser, "qp"))
