"""Fixtures of the server tests: a REAL uvicorn server on a free loopback port.

``running_server(...)`` starts a lockstep :class:`CellService` (parked at t = 0 unless told
otherwise) behind ``create_app`` in a uvicorn server on a background thread, yields a
:class:`server_util.Served` handle, and shuts everything down (joining every thread it started).
``server`` is one such server per test module.
"""

from __future__ import annotations

import pytest
from server_util import running_server


@pytest.fixture(scope="module")
def server():
    with running_server() as served:
        yield served
