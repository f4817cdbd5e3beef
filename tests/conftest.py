"""Shared by every test: tests/ on sys.path, so the helpers in tests/support import as
``support.<module>`` (the package itself holds no test helpers)."""

from __future__ import annotations

import sys
from pathlib import Path

_TESTS = str(Path(__file__).resolve().parent)
if _TESTS not in sys.path:
    sys.path.append(_TESTS)  # last: a test folder's own helpers (server_util, ...) come first
