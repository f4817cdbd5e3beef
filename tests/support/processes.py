"""Process helpers of the tests."""

from __future__ import annotations

import os


def gone(pid: int) -> bool:
    """Whether no process has this pid (a child that was stopped and reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False
