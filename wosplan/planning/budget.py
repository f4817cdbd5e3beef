"""What one planning request may spend: a work counter shared by every QP solve of the request
(its own attempt, every policy trial, the re-solve of a search's plan), and a wall-clock deadline.

Work is counted in row-iterations: one solver iteration over one constraint row (an OSQP iteration
on a problem of m rows costs m; an active-set step, which checks every sample row, costs the rows).
That tracks time within a few times whatever the problem's size, where counting iterations alone
lets one full-problem OSQP solve over 10^5 rows take as long as 10^4 small ones. A solver may only
start work the budget still covers; once it is spent, or the deadline has passed, no QP work starts
and a joint not yet settled counts as not settled. A budget so never accepts an answer: every answer
is still checked (equalities and every row) before it is used.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["DEFAULT_DEADLINE_S", "DEFAULT_WORK_BUDGET", "Budget"]

#: Row-iterations one request may spend: about 1 s of QP work on the 2-core VM (~25 ns each,
#: measured on full-problem OSQP at 5·10^4 rows and on the screened solver's 48-row problems),
#: ~40x what a binding 5-waypoint request with a stretch search spends.
DEFAULT_WORK_BUDGET = 40_000_000
#: Wall-clock deadline of one request [s], the last line behind the work budget.
DEFAULT_DEADLINE_S = 2.0


class Budget:
    """One request's budget: ``limit`` row-iterations, and a deadline ``seconds`` after ``start``
    (a :func:`time.perf_counter` time; None: no deadline). ``interrupted``: asked with the
    deadline, True ends the budget at once (the service's: a stop arrived for the robot).
    ``spent`` counts what was charged; ``reason`` is ``effort``, ``deadline`` or ``interrupted``
    once the budget ran out (None until then)."""

    __slots__ = ("deadline", "interrupted", "limit", "reason", "spent")

    def __init__(
        self, limit: int, seconds: float | None, start: float, interrupted: Callable[[], bool] | None = None
    ) -> None:
        self.limit = int(limit)
        self.deadline = None if seconds is None else start + float(seconds)
        self.interrupted = interrupted
        self.spent = 0
        self.reason: str | None = None

    def charge(self, work: int) -> None:
        self.spent += int(work)

    def decline(self) -> None:
        """What a solver calls when what is left cannot cover the work it would start."""
        self.reason = self.reason or "effort"

    def left(self) -> int:
        """Row-iterations still to spend (0 once the budget is out, by effort, deadline or
        interruption)."""
        return 0 if self.out() else self.limit - self.spent

    def seconds_left(self) -> float | None:
        return None if self.deadline is None else max(0.0, self.deadline - time.perf_counter())

    @contextmanager
    def share(self, fraction: float) -> Iterator[None]:
        """Within it, at most ``fraction`` of :attr:`limit` more may be spent: a phase whose work is
        optional (a search that refines an answer already found) cannot take the whole budget.
        Afterwards the limit is whole again, and the budget is out only if it was before, or for a
        reason other than the phase's share (the deadline, an interruption)."""
        limit, reason = self.limit, self.reason
        self.limit = min(limit, self.spent + max(0, int(fraction * limit)))
        shared = self.limit < limit  # (else the phase's end is the budget's own)
        try:
            yield
        finally:
            self.limit = limit
            if shared and reason is None and self.reason == "effort" and self.spent < limit:
                self.reason = None

    def out(self) -> bool:
        """Whether the budget ran out (and why, in :attr:`reason`)."""
        if self.reason is None:
            if self.spent >= self.limit:
                self.reason = "effort"
            elif self.deadline is not None and time.perf_counter() >= self.deadline:
                self.reason = "deadline"
            elif self.interrupted is not None and self.interrupted():
                self.reason = "interrupted"
        return self.reason is not None

    def details(self) -> dict[str, object]:
        return {"reason": self.reason, "spent": self.spent, "limit": self.limit}

    def why(self) -> str:
        """Why the budget ran out, as the end of a sentence ("planning stopped early: ...")."""
        if self.reason == "deadline":
            return "its deadline passed"
        if self.reason == "interrupted":
            return "it was interrupted"
        return f"its QP work reached the budget of {self.limit} row-iterations"

    def explain(self, err: Any, retract: str = "") -> None:
        """Add to a request's failure ``err`` (an InfeasibleError) that its budget ran out, so the
        search stopped early; ``retract``: a suffix of its message that claimed no scale works."""
        why = self.why()
        best = err.details.get("min_scale")
        found = f"the best scale found so far is {best:.4g}" if best is not None else "no scale found so far"
        err.message = err.message.removesuffix(retract) + f"; planning stopped early: {why} ({found})"
        err.details["budget"] = self.details()
        err.details["best_scale"] = best
        err.args = (err.message,)
