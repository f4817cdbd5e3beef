"""The one dated benchmark table: the same code as ``wosplan bench report``.

Run from the repository root: ``python benchmarks/report.py [--quick]`` (writes docs/benchmarks.md).
"""

import sys

from wosplan.bench import report
from wosplan.bench._common import script_main

if __name__ == "__main__":
    sys.exit(script_main(report.add_parser, "report"))
