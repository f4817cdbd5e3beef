"""Every request's QP work is bounded (:mod:`wosplan.planning.budget`): a search that runs out stops
with what it found (checked) or not found, saying so; it never accepts an unchecked answer.

The long case is the FR3's straight line from its home TCP to the mirror pose (-x, -y) in 3 s, in
``linear`` path mode: 46 joint waypoints (the inserted poses), joints 1 and 7 turning fast past the
base axis. Under ``stretch`` its search once spent minutes in full-problem OSQP (no reduced form
beyond ~2·10^4 sample rows, 4000 iterations a trial over up to 2·10^5 rows). Assertions are on the
work counter, never on wall time; the deadline is off where the outcome must not depend on speed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from planning_reference import limit_excess
from planning_util import FC, make_limits

from wosplan.config import load_cell
from wosplan.errors import InfeasibleError, ValidationError
from wosplan.planning.budget import DEFAULT_WORK_BUDGET
from wosplan.planning.planner import Planner
from wosplan.planning.screened import thread_pool

DATA = Path(__file__).parent / "data" / "fr3_linear_mirror.npz"
#: What one solver call may overrun the budget by: the screened solver's last round (every
#: tolerance's iterations over its full working set), or one reduced-form build.
OVERRUN = max(2 * 1000 * 48, 2_000_000)


def _mirror_line(**options):
    cfg = load_cell().robot("fr3")
    d = np.load(DATA)
    planner = Planner(cfg.limits, degree=cfg.degree, control_hz=cfg.control_hz, **options)
    return planner, d["initial"], d["waypoints"], d["durations"]


def _velocity_breach():
    """3 joints, joint 2 too fast in its second segment: stretch finds a scale by bisection."""
    planner = Planner(make_limits(3, v=1.0, a=100.0), degree=5, control_hz=FC, deadline_s=None)
    W = np.array([[0.01, 0.02, 0.0], [0.02, 2.0, 0.05]])
    return planner, np.zeros((3, 3)), W, np.array([1.0, 1.0])


@pytest.mark.timeout(120)
def test_long_binding_stretch_ends_within_its_budget() -> None:
    planner, init, W, D = _mirror_line(deadline_s=None)
    sol = planner.solve(init, W, D, policy="stretch")
    # each quick trial's full-problem OSQP is capped (~0.1 s of work), so the whole search, up
    # to scale 64 and its 2·10^5 rows, ends well inside the request's budget: not found
    assert not sol.found and sol.trajectory is None
    assert 0 < sol.work <= DEFAULT_WORK_BUDGET and sol.budget_out is None
    assert sol.searches >= 7  # the fast-path bracket up to MAX_SCALE, then the QP trials
    assert isinstance(sol.error, InfeasibleError) and sol.error.limit is not None
    assert "planning stopped early" not in sol.error.message


@pytest.mark.timeout(120)
def test_a_long_search_that_runs_out_says_so() -> None:
    planner, init, W, D = _mirror_line(deadline_s=None, work_budget=3_000_000)
    sol = planner.solve(init, W, D, policy="stretch")
    assert not sol.found and sol.budget_out == "effort"
    assert 0 < sol.work <= 3_000_000 + OVERRUN  # a solver the rest cannot pay for does not start
    err = sol.error
    assert isinstance(err, InfeasibleError)
    assert err.details["budget"] == {"reason": "effort", "spent": sol.work, "limit": 3_000_000}
    assert err.details["best_scale"] is None
    assert "planning stopped early" in err.message and "budget" in err.message
    with pytest.raises(InfeasibleError, match="planning stopped early"):
        planner.plan(init, W, D, policy="stretch")
    # reject: min_scale is what the search found before it stopped (none), not "no scale works"
    rej = planner.solve(init, W, D, policy="reject")
    assert not rej.found and rej.budget_out == "effort"
    assert rej.error.min_scale is None and "no duration scale up to" not in rej.error.message


def test_a_budget_cut_stretch_keeps_its_best_checked_scale() -> None:
    planner, init, W, D = _velocity_breach()
    full = planner.solve(init, W, D, policy="stretch")
    assert full.found and full.budget_out is None and full.work > 0
    # (a twentieth: a little more than the request's own QP attempt, so the refinement's share is
    # what is left, and it runs the budget out)
    cut = Planner(planner.limits, degree=5, control_hz=FC, deadline_s=None, work_budget=full.work // 20)
    sol = cut.solve(init, W, D, policy="stretch")
    assert sol.budget_out == "effort" and sol.work <= full.work // 20 + OVERRUN
    # the bracket's fast-path scale (free) or a refinement checked before the budget ran out
    assert sol.found and sol.applied == "stretch" and sol.scale >= full.scale
    assert max(limit_excess(sol.trajectory, cut.limits, FC).values()) <= 1e-5


def test_the_refinement_spends_at_most_its_share_of_the_budget() -> None:
    planner, init, W, D = _velocity_breach()
    full = planner.solve(init, W, D, policy="stretch")
    assert full.found and full.scale > 1.0
    # exactly what the unbounded search spent: a quarter of it is less than its refinement took
    tight = Planner(planner.limits, degree=5, control_hz=FC, deadline_s=None, work_budget=full.work)
    sol = tight.solve(init, W, D, policy="stretch")
    assert sol.found and sol.applied == "stretch" and sol.scale >= full.scale
    assert sol.work < full.work and sol.budget_out is None  # the share ran out, not the budget
    assert max(limit_excess(sol.trajectory, tight.limits, FC).values()) <= 1e-5
    rej = tight.solve(init, W, D, policy="reject")
    assert not rej.found and rej.budget_out is None and rej.error.min_scale == pytest.approx(sol.scale)
    assert "planning stopped early" not in rej.error.message


def test_no_budget_leaves_the_fast_path_and_stops_the_qp() -> None:
    planner, init, W, D = _velocity_breach()
    none = Planner(planner.limits, degree=5, control_hz=FC, deadline_s=None, work_budget=0)
    easy = none.solve(init, W, D * 10.0)  # no limit binds: the fast path pays nothing
    assert easy.found and easy.path == "fast" and easy.work == 0 and easy.budget_out is None
    sol = none.solve(init, W, D, policy="reject")
    assert not sol.found and sol.budget_out == "effort" and sol.work == 0
    assert sol.error.details["budget"]["reason"] == "effort"


def test_a_passed_deadline_stops_the_search() -> None:
    planner, init, W, D = _velocity_breach()
    late = Planner(planner.limits, degree=5, control_hz=FC, deadline_s=1e-9)
    sol = late.solve(init, W, D, policy="reject")
    assert not sol.found and sol.budget_out == "deadline"
    assert sol.error.details["budget"]["reason"] == "deadline"
    assert "deadline" in sol.error.message
    assert sol.work == 0  # a passed deadline starts no QP work
    # nor on a long request, where full-problem OSQP would otherwise run (its time limit is set)
    planner, init, W, D = _mirror_line(deadline_s=1e-9)
    sol = planner.solve(init, W, D, policy="stretch")
    assert not sol.found and sol.budget_out == "deadline" and sol.work == 0


BAD_OPTIONS = [("work_budget", -1), ("work_budget", 1.5), ("deadline_s", 0.0), ("deadline_s", float("nan"))]


@pytest.mark.parametrize(("field", "value"), BAD_OPTIONS)
def test_bad_budget_options_are_refused(field: str, value: float) -> None:
    with pytest.raises(ValidationError) as info:
        Planner(make_limits(3), **{field: value})
    assert info.value.details["field"] == field


def test_the_screened_pool_budget_is_what_the_overrun_assumes() -> None:
    pool = thread_pool()
    assert len(pool.eps) * pool._settings["max_iter"] * 48 <= OVERRUN
