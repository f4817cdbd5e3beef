"""Third-party packages only some commands need, checked when such a command starts.

pybullet (the simulated cell's physics) is needed by ``wosplan serve`` and the benchmarks that run
a daemon; httpx by the benchmark clients. ``wosplan bench qp`` and ``wosplan robots`` need neither,
so a board where one is missing or does not import (a failed source build on aarch64, a missing
system library) still runs them, and the commands that do need it say so in one line instead of a
traceback from deep in an import.
"""

from __future__ import annotations

import importlib

__all__ = ["PACKAGES", "MissingDependencyError", "require"]

#: module -> (what it is for, how to install it)
PACKAGES: dict[str, tuple[str, str]] = {
    "pybullet": (
        "the physics simulator of the simulated cell",
        "pip install pybullet (PyPI has no aarch64 wheel: there it builds from source, see "
        "docs/embedded.md)",
    ),
    "httpx": ("the benchmarks' HTTP client", 'pip install -e ".[bench]"'),
    "paho": ("the MQTT client of bench mqtt", 'pip install -e ".[mqtt]"'),
}


class MissingDependencyError(ImportError):
    """``command`` needs ``module``, which is missing or does not import; the message says how to
    install it."""

    def __init__(self, command: str, module: str, cause: BaseException) -> None:
        purpose, install = PACKAGES.get(module, ("", f"pip install {module}"))
        what = f"{module} ({purpose})" if purpose else module
        super().__init__(
            f"{command} needs {what}, which does not import here ({type(cause).__name__}: {cause}); "
            f"install it: {install}",
            name=module,
        )
        self.command = command
        self.module = module


def require(module: str, command: str) -> None:
    """Import ``module`` or raise :class:`MissingDependencyError` naming it and ``command``."""
    try:
        importlib.import_module(module)
    except ImportError as exc:  # missing, or present but its compiled part does not load
        raise MissingDependencyError(command, module, exc) from exc
