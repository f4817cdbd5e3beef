"""Sub-commands of ``wosplan bench``.

``wosplan.cli.main`` calls :func:`add_parsers` with the ``bench`` sub-parser set and then
``args.func(args)``; every parser sets ``func`` to a callable returning an int exit code.

Hook for ``e2e``: a module ``wosplan.bench.e2e`` exposing ``add_parser(subparsers)`` (the same
contract as :func:`wosplan.bench.qp.add_parser`) is registered automatically when it imports.
"""

from __future__ import annotations

import argparse
import importlib

__all__ = ["add_parsers"]


def add_parsers(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register ``qp`` and, if ``wosplan.bench.e2e`` is importable, ``e2e``."""
    from wosplan.bench import qp

    qp.add_parser(subparsers)
    try:
        e2e = importlib.import_module("wosplan.bench.e2e")
    except ImportError as exc:
        if exc.name != "wosplan.bench.e2e":
            raise  # e2e exists but one of its own imports is broken: say so
        return
    e2e.add_parser(subparsers)
