"""What a planner is given: its options (:class:`PlannerOptions`) and, per request, the initial
state, waypoints and durations (:func:`validate_request`). Bad input raises a
:class:`~wosplan.errors.ValidationError` naming the field, value and bound; a waypoint outside the
position limits an :class:`~wosplan.errors.InfeasibleError` (no timing can fix it)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from wosplan.errors import InfeasibleError, ValidationError
from wosplan.planning.budget import DEFAULT_DEADLINE_S, DEFAULT_WORK_BUDGET
from wosplan.planning.limits import JointLimits
from wosplan.planning.qp import CostKind
from wosplan.planning.solvers import DEFAULT_QP_SOLVER, SOLVER_ORDERS, QPSolver

__all__ = ["POLICIES", "InfeasiblePolicy", "PlannerOptions", "shortest_duration", "validate_request"]

InfeasiblePolicy = Literal["reject", "stretch", "tail"]
POLICIES = ("reject", "stretch", "tail")


#: Options that older versions took, and what replaced them (named in the error).
_REMOVED_OPTIONS = {"cache_size": " (removed: the structure cache is bounded by cache_bytes alone)"}


@dataclass(frozen=True)
class PlannerOptions:
    """How a :class:`~wosplan.planning.Planner` plans (every field is also a keyword of
    ``Planner(limits, ...)``).

    degree: polynomial degree L (>= 4). control_hz: rate of the inequality samples, the
    dispatcher's rate [Hz]. cost: ``exact`` jerk integral or the paper's ``sampled`` sum.
    max_waypoints: cap on N. cache_bytes: memory the planner's QP structures may hold [bytes]
    (their arrays, fast maps and OSQP set-ups, as measured when used; least recently used out
    first, :mod:`wosplan.planning.cache`). between_ticks: also keep velocity and acceleration within
    their limits between the control ticks (convex-hull rows, default), not only at them as the
    paper does; a realtime tick that runs late samples between the ticks. qp_solver: the solver
    order for a joint whose equality optimum breaks a limit (:data:`~wosplan.planning.solvers.
    SOLVER_ORDERS`): ``osqp`` (default: OSQP on the reduced QP over a working set of rows, the
    exact active set finishing what it does not settle) or ``active-set`` (the exact dual active
    set first, a little faster). work_budget: QP work one request may spend, all its trials
    together, in row-iterations (:mod:`wosplan.planning.budget`); deadline_s: wall-clock time one
    request may plan for [s] (None: none), the last line behind it. A request that runs out is
    answered with what its search found so far (checked), or not found, saying so.
    """

    degree: int = 5
    control_hz: float = 100.0
    cost: CostKind = "exact"
    max_waypoints: int = 10_000
    cache_bytes: int = 48 * 2**20
    between_ticks: bool = True
    qp_solver: QPSolver = DEFAULT_QP_SOLVER
    work_budget: int = DEFAULT_WORK_BUDGET
    deadline_s: float | None = DEFAULT_DEADLINE_S

    @classmethod
    def with_overrides(cls, options: PlannerOptions | None, overrides: dict[str, Any]) -> PlannerOptions:
        """``options`` (default: the defaults) with ``overrides`` applied, checked.

        Raises:
            ValidationError: an unknown option (named, with the options there are) or a bad value.
        """
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            hint = _REMOVED_OPTIONS.get(unknown[0], "")
            raise ValidationError(
                f"unknown planner option {unknown[0]!r}{hint}; the options are {', '.join(names)}",
                field=unknown[0],
            )
        opts = dataclasses.replace(options or cls(), **overrides)
        opts.check()
        return opts

    def check(self) -> None:
        """Raise :class:`ValidationError` naming the first bad option."""
        degree, hz = self.degree, self.control_hz
        if not isinstance(degree, int | np.integer) or degree < 4:
            raise ValidationError(
                f"degree must be an integer >= 4, got {degree!r}", field="degree", value=degree
            )
        if not (isinstance(hz, int | float) and math.isfinite(hz) and hz > 0):
            raise ValidationError(f"control_hz must be a positive number, got {hz!r}", field="control_hz")
        if self.cost not in ("exact", "sampled"):
            raise ValidationError(f"cost must be 'exact' or 'sampled', got {self.cost!r}", field="cost")
        if not (isinstance(self.max_waypoints, int) and self.max_waypoints >= 1):
            raise ValidationError("max_waypoints must be an integer >= 1", field="max_waypoints")
        if not (isinstance(self.work_budget, int | np.integer) and self.work_budget >= 0):
            raise ValidationError(
                f"work_budget must be an integer >= 0, got {self.work_budget!r}", field="work_budget"
            )
        dl = self.deadline_s
        if dl is not None and not (isinstance(dl, int | float) and math.isfinite(dl) and dl > 0):
            raise ValidationError(
                f"deadline_s must be a positive number or None, got {dl!r}", field="deadline_s"
            )
        if self.qp_solver not in SOLVER_ORDERS:
            raise ValidationError(
                f"qp_solver must be 'active-set' or 'osqp', got {self.qp_solver!r}", field="qp_solver"
            )


def shortest_duration(control_hz: float) -> float:
    """The shortest segment accepted [s]: one control period (less rounding). A segment shorter
    than one tick has no tick inside it, so nothing would bound it."""
    return 1.0 / control_hz - 1e-9


def validate_request(
    opts: PlannerOptions,
    limits: JointLimits,
    initial: np.ndarray,
    waypoints: np.ndarray,
    durations: np.ndarray,
    policy: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check shapes, finiteness, durations and position limits; return float arrays.

    initial: (3, dof) or (4, dof) rows q, qd, qdd [, jerk]. waypoints: (N, dof) [rad].
    durations: (N,) [s]. Raises :class:`ValidationError` or :class:`InfeasibleError`.
    """
    dof = limits.dof
    try:
        init = np.asarray(initial, dtype=float)
        W = np.asarray(waypoints, dtype=float)
        D = np.asarray(durations, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"initial state, waypoints and durations must be numeric: {exc}") from exc
    if init.ndim != 2 or init.shape[0] not in (3, 4) or init.shape[1] != dof:
        raise ValidationError(
            f"initial state must have shape (3, {dof}) (q, qd, qdd), got {init.shape}", field="initial"
        )
    if not np.isfinite(init[:3]).all():
        raise ValidationError("initial state must be finite", field="initial")
    if D.ndim != 1 or D.size == 0:
        raise ValidationError("durations must be a non-empty list", field="durations")
    N = D.size
    if opts.max_waypoints < N:
        raise ValidationError(
            f"{N} waypoints is more than the cap of {opts.max_waypoints}",
            field="waypoints",
            count=N,
            cap=opts.max_waypoints,
        )
    if W.ndim != 2 or W.shape != (N, dof):
        raise ValidationError(
            f"waypoints must have shape ({N}, {dof}) to match {N} durations and {dof} joints, "
            f"got {W.shape}",
            field="waypoints",
        )
    lim = limits
    dt = 1.0 / opts.control_hz
    d_lo = shortest_duration(opts.control_hz)
    if (
        # NaN compares False, and inf fails the bound: both fall to the detailed checks below
        all(d_lo <= d < math.inf for d in D.tolist())
        and (lim.q_min <= W).all()
        and (lim.q_max >= W).all()
        and policy in POLICIES
        and (opts.degree > 4 or N > 1)
    ):
        return init, W, D  # the common case: all checks pass (each is repeated below on failure)
    bad = np.argwhere(~np.isfinite(W)) if not np.isfinite(W).all() else ()
    if len(bad):
        i, j = (int(v) for v in bad[0])
        raise ValidationError(
            f"waypoint {i} joint {j} is {W[i, j]}; every value must be finite",
            field=f"waypoints[{i}][{j}]",
            waypoint=i,
            joint=j,
        )
    bad_d = (
        np.nonzero(~np.isfinite(D) | (D <= 0))[0] if not (np.isfinite(D).all() and D.min() > 0) else ()
    )
    if len(bad_d):
        i = int(bad_d[0])
        raise ValidationError(
            f"duration of waypoint {i} is {D[i]}; durations must be finite and > 0 [s]",
            field=f"durations[{i}]",
            waypoint=i,
            value=float(D[i]),
        )
    if D.min() < d_lo:
        i = int(np.argmin(D))
        # the limits are kept at the control ticks: a segment shorter than one tick has no tick
        # inside it, so nothing would bound it (and policy searches on it blow up)
        raise ValidationError(
            f"duration of waypoint {i} is {D[i]:.6g} s, shorter than one control period of this "
            f"robot ({dt:.6g} s at {opts.control_hz:g} Hz); waypoints must be at least one "
            "dispatcher tick apart",
            field=f"durations[{i}]",
            waypoint=i,
            value=float(D[i]),
            bound=dt,
        )
    if opts.degree == 4 and N < 2:
        raise ValidationError(
            "degree 4 cannot meet the 6 boundary conditions of a single segment; "
            "use degree >= 5 or at least 2 waypoints",
            field="degree",
        )
    if policy not in POLICIES:
        raise ValidationError(
            f"on_infeasible must be one of {', '.join(POLICIES)}; got {policy!r}", field="on_infeasible"
        )
    outside = (lim.q_min > W) | (lim.q_max < W)
    out = np.argwhere(outside) if outside.any() else ()
    if len(out):
        i, j = (int(v) for v in out[0])
        raise InfeasibleError(
            f"waypoint {i}: {lim.joint_name(j)} = {W[i, j]:.6g} rad is outside its position limits "
            f"[{lim.q_min[j]:.6g}, {lim.q_max[j]:.6g}]; no timing can fix that",
            joint=j,
            joint_name=lim.joint_name(j),
            segment=i,
            limit="position",
            value=float(W[i, j]),
            bound=float(lim.q_max[j] if W[i, j] > lim.q_max[j] else lim.q_min[j]),
            min_scale=None,
        )
    return init, W, D
