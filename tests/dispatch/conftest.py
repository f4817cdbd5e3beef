"""Fixtures of the dispatch tests."""

from __future__ import annotations

import pytest


class ManualClock:
    """A real-time-like (non-lockstep) clock whose time the test sets."""

    is_lockstep = False

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep_until(self, t, spin_margin=None, stop=None) -> bool:
        self.t = max(self.t, t)
        return True


@pytest.fixture
def manual_clock() -> ManualClock:
    return ManualClock()
