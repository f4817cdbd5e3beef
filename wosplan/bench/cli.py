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
    """Register ``qp`` and each of ``wosplan.bench.e2e``, ``.tail``, ``.soak`` that imports."""
    from wosplan.bench import qp

    qp.add_parser(subparsers)
    for name in ("wosplan.bench.e2e", "wosplan.bench.tail", "wosplan.bench.soak", "wosplan.bench.mqtt"):
        try:
            mod = importlib.import_module(name)
        except ImportError as exc:
            if exc.name != name:
                raise  # the module exists but one of its own imports is broken: say so
            continue
        mod.add_parser(subparsers)
