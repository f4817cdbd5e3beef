"""The tail benchmark (issue 10): the same code as ``wosplan bench tail``.

Run: ``python benchmarks/bench_tail.py [--speeds 0.1 0.5 1] [--json]``.
"""

from __future__ import annotations

import argparse
import sys

from wosplan.bench import tail


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_tail.py")
    sub = parser.add_subparsers(dest="bench")
    tail.add_parser(sub)
    args = parser.parse_args(["tail", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
