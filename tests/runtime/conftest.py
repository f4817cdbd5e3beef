"""Fixtures of the runtime tests: the server tests' helpers (server_util) on sys.path."""

from __future__ import annotations

import sys
from pathlib import Path

_SERVER = str(Path(__file__).resolve().parents[1] / "server")
if _SERVER not in sys.path:
    sys.path.insert(0, _SERVER)
