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


def ended(pid: int) -> bool:
    """Whether this process has ended: gone, or a zombie not reaped yet (an orphan waits for
    whatever reaps orphans here, which in a container may be nobody)."""
    if gone(pid):
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True
