"""The examples' own dependencies beyond wosplan's, checked before anything else is imported.

``pip install -e .`` installs the daemon; the examples also plot (matplotlib) and talk HTTP
(httpx): the ``examples`` extra of ``pyproject.toml``. Importing this module (first, in each
example) ends the program with exit code 2 and the one install command when one is missing or
broken, instead of a traceback from deep in an import.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

__all__ = ["INSTALL", "NEEDED", "missing"]

#: The modules the ``examples`` extra provides.
NEEDED = ("matplotlib", "httpx")
INSTALL = 'pip install -e ".[examples]"'


def missing() -> list[str]:
    """The modules of :data:`NEEDED` that do not import."""
    gone = []
    for module in NEEDED:
        try:
            importlib.import_module(module)
        except ImportError:
            gone.append(module)
    return gone


_gone = missing()
if _gone:
    print(
        f"{Path(sys.argv[0]).name or 'this example'} needs {' and '.join(_gone)}, which the examples "
        f"extra installs; from the repository root: {INSTALL}",
        file=sys.stderr,
    )
    raise SystemExit(2)
