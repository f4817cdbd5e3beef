"""Fixtures of the linear-path tests: one real lockstep daemon (``tests/server/server_util.py``)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))

from server_util import running_server


@pytest.fixture(scope="module")
def server():
    with running_server() as served:
        yield served
