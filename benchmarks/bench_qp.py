"""The QP benchmark of issue 7 (the paper's Fig. 4): the same code as ``wosplan bench qp``.

Run: ``python benchmarks/bench_qp.py [--robot ur5] [--samples 400] [--json] [--plot fig4.png]``.
"""

from __future__ import annotations

import argparse
import sys

from wosplan.bench import qp


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_qp.py")
    sub = parser.add_subparsers(dest="bench")
    qp.add_parser(sub)
    args = parser.parse_args(["qp", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
