"""The e2e benchmark (issue 7 and 10): the same code as ``wosplan bench e2e``.

Run: ``python benchmarks/bench_e2e.py [--seconds 5] [--quick] [--json] [--daemon subprocess|inprocess]``
(default ``subprocess``: the daemon in a child process, so the clients do not share its GIL).
"""

from __future__ import annotations

import argparse
import sys

from wosplan.bench import e2e


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_e2e.py")
    sub = parser.add_subparsers(dest="bench")
    e2e.add_parser(sub)
    args = parser.parse_args(["e2e", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
