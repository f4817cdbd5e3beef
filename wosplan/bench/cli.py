"""Sub-commands of ``wosplan bench``.

``wosplan.cli.main`` calls :func:`add_parsers` with the ``bench`` sub-parser set and then
``args.func(args)``; every parser sets ``func`` to a callable returning an int exit code.

A bench module ``wosplan.bench.<name>`` exposing ``add_parser(subparsers)`` (the contract of
:func:`wosplan.bench.qp.add_parser`) joins by adding its name to :data:`MODULES`; one whose
third-party dependency is missing is registered as a command that names the missing package.
"""

from __future__ import annotations

import argparse
import importlib

from wosplan._requires import MissingDependencyError

__all__ = ["MODULES", "add_parsers"]

#: The bench modules registered as ``wosplan bench <name>``, in help order.
MODULES: tuple[str, ...] = ("qp", "e2e", "tail", "soak", "mqtt", "franka", "echo", "report", "teleop")


def add_parsers(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register ``add_parser`` of each module of :data:`MODULES`."""
    for short in MODULES:
        name = f"wosplan.bench.{short}"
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
