"""Sub-commands of ``wosplan bench``.

``wosplan.cli.main`` calls :func:`add_parsers` with the ``bench`` sub-parser set and then
``args.func(args)``; every parser sets ``func`` to a callable returning an int exit code.

Hook for ``e2e``: a module ``wosplan.bench.e2e`` exposing ``add_parser(subparsers)`` (the same
contract as :func:`wosplan.bench.qp.add_parser`) is registered automatically when it imports.
"""

from __future__ import annotations

import argparse
import importlib

from wosplan._requires import MissingDependencyError

__all__ = ["add_parsers"]


def add_parsers(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register ``qp`` and each of ``wosplan.bench.e2e``, ``.tail``, ``.soak`` that imports."""
    from wosplan.bench import qp

    qp.add_parser(subparsers)
    for name in ("wosplan.bench.e2e", "wosplan.bench.tail", "wosplan.bench.soak", "wosplan.bench.mqtt"):
        try:
            mod = importlib.import_module(name)
        except ImportError as exc:
            if exc.name == name:
                continue
            if exc.name is None or exc.name.split(".")[0] == "wosplan":
                raise  # the module exists but one of its own imports is broken: say so
            _unavailable(subparsers, name, exc)  # a third-party package is missing: say which
            continue
        mod.add_parser(subparsers)


def _unavailable(subparsers: argparse._SubParsersAction, name: str, exc: ImportError) -> None:  # type: ignore[type-arg]
    """Register ``name``'s command so that running it names the missing package (exit code 2)."""
    command = "wosplan bench " + name.rsplit(".", 1)[1]
    module = (exc.name or "").split(".")[0]
    # no option prefix: whatever follows (options included) is taken, and the command says why not
    p = subparsers.add_parser(
        name.rsplit(".", 1)[1], help=f"(unavailable: needs {module})", prefix_chars="\0", add_help=False
    )
    p.add_argument("args", nargs="*")

    def fail(_args: argparse.Namespace) -> int:
        raise MissingDependencyError(command, module, exc)

    p.set_defaults(func=fail)
