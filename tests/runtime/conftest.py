"""Fixtures of the runtime tests: the tests' own driver families (tests/support) on sys.path."""

from __future__ import annotations

import sys
from pathlib import Path

_TESTS = Path(__file__).resolve().parents[1]
for _d in (_TESTS / "support", _TESTS / "server"):
    if str(_d) not in sys.path:
        sys.path.insert(0, str(_d))
