"""``wosplan bench qp``: the paper's Fig. 4 timing experiment on the real code path.

Scenario (chosen to be realistic and feasible, and printed with the results):

* a robot of the default cell (``ur5`` unless ``--robot``), its limits, degree and control rate;
* a Cartesian target moving on a smooth closed curve in front of the robot's home pose: a circle of
  radius 5 cm in the base y-z plane with a 1 cm, 2x-frequency wobble in x, one lap every 8 s
  (about 4 cm/s), at the home orientation;
* a streaming client at ``--rate`` Hz: request k, sent at t_k = k / rate, carries the next
  ``--waypoints`` target poses t_k + i / rate (i = 1 .. n), each with duration 1 / rate; every
  request preempts the previous one (the paper's teleoperation mode);
* as the daemon does: the IK of the buffer seeded at the reference position (``IKSolver.solve_path``),
  the initial state the previous plan evaluated at the switch tick t_k, ``Planner.solve`` with
  ``start_time = t_k`` and ``on_infeasible = tail`` (the stream's last segment must stop).

Timings per request [ms]: ``plan`` = Planner.solve (IK excluded), ``request`` = IK + plan,
``qp`` = ``Solution.timing['solve_ms']`` (the QP work alone), ``ik`` = IK alone. The baseline
(:class:`~wosplan.planning.baseline.PaperBaselinePlanner`: absolute-time monomials, one fresh OSQP
problem per joint per request, default OSQP settings) solves the same waypoints from the same
initial state with the durations our plan used, in the same run but in a pass of its own after
ours (interleaved, its fresh OSQP set-ups evict our caches between requests and inflate our p50
~2.5x, which no daemon request sees); ``speedup_p50`` is its p50 over our ``plan`` p50.

New durations: the same stream again with each duration ``1/rate`` times a seeded uniform factor
in ``[0.8, 1.2]``, new in every request, as a timestamped stream's durations are: every request
builds its QP structure (issue 3's "including building the problem, when no limit binds"; the
targets are computed over the requests where no limit bound: nothing applied, every joint on the
fast path; the table shows all of them).
The report ends with issue 3's speed targets against this run's figures.

With ruckig installed, one rest-to-rest target per sample is timed with ruckig and with
``Planner.solve`` (N = 1, the duration found once by ``stretch`` for that target).

Binding limits (``--binding-samples``; 0 skips): seeded random requests from a rest state near home
(N in 1..5, steps up to 0.6 rad per joint, durations 0.2-0.6 s), each scaled, outside the timing,
to a uniform duration scale between the smallest one the QP can meet and the one the equality
optimum needs. So a limit binds on at least one joint and the QP is feasible: the case issue 3's
"when limits bind: p99 <= 5 ms" is about. Every request has new durations (a cold structure), as a
fresh request does. Timed: ``Planner.solve(policy="reject")`` with ``qp_solver="osqp"`` (the
default: OSQP on the reduced QP over a working set of rows) and with ``qp_solver="active-set"``
(the exact dual active set first) in the same run, and the same requests 5 % faster than the QP
can meet (refused, with the ``min_scale`` search the ``reject`` answer carries; default solver).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from wosplan.bench._common import (
    format_summary,
    histogram_text,
    machine_info,
    robot_config,
    summarize,
    summary_header,
)
from wosplan.errors import ValidationError, WosplanError

__all__ = ["QPBenchConfig", "add_parser", "run", "run_cli"]

#: Requests run before timing starts (structure cache, OSQP set-up, allocator warm-up).
WARMUP = 20
#: Circle radius [m], lap period [s], wobble amplitude [m] of the moving target.
RADIUS, PERIOD, WOBBLE = 0.05, 8.0, 0.01


@dataclass(frozen=True)
class QPBenchConfig:
    """Settings of one bench run.

    robot: robot id in the cell. samples: timed requests. waypoints: buffer length n.
    degree: polynomial degree L (None: the robot's). rate: client rate [Hz].
    ruckig_samples: rest-to-rest targets timed against ruckig (0 to skip). binding_samples:
    binding-limit requests (0 to skip). seed: RNG seed.
    """

    robot: str = "ur5"
    samples: int = 400
    waypoints: int = 5
    degree: int | None = 5
    rate: float = 20.0
    ruckig_samples: int = 1000
    binding_samples: int = 100
    seed: int = 0

    def check(self) -> None:
        """Raise :class:`ValidationError` for settings no run could use."""
        if self.samples < 1:
            raise ValidationError("--samples must be >= 1", field="samples")
        if self.waypoints < 1:
            raise ValidationError("--waypoints must be >= 1", field="waypoints")
        if self.degree is not None and self.degree < 4:
            raise ValidationError("--degree must be >= 4", field="degree")
        if not (self.rate > 0 and np.isfinite(self.rate)):
            raise ValidationError("--rate must be a positive number [Hz]", field="rate")
        if self.ruckig_samples < 0:
            raise ValidationError("--ruckig-samples must be >= 0", field="ruckig_samples")
        if self.binding_samples < 0:
            raise ValidationError("--binding-samples must be >= 0", field="binding_samples")


def _target(t: float, p0: np.ndarray) -> np.ndarray:
    """Target position at time t [s]: circle in y-z around p0 plus an x wobble [m]."""
    w = 2.0 * np.pi / PERIOD
    return p0 + np.array(
        [WOBBLE * np.sin(2.0 * w * t), RADIUS * np.sin(w * t), RADIUS * (np.cos(w * t) - 1.0)]
    )


def _stream(cfg: QPBenchConfig, jitter: float = 0.0, baseline: bool = True) -> dict[str, Any]:
    """Run the streaming scenario: our planner on every request as the daemon runs it (IK, then
    plan), then, with ``baseline``, the paper baseline on the same recorded requests in a second
    pass. ``jitter`` > 0: each request's durations are ``1/rate`` times a uniform factor in
    ``[1 - jitter, 1 + jitter]``, new every request (as a timestamped stream's are), so no QP
    structure is ever reused."""
    from wosplan.kinematics import IKSolver, RobotModel
    from wosplan.planning.baseline import PaperBaselinePlanner
    from wosplan.planning.planner import Planner

    robot = robot_config(cfg.robot)
    degree = cfg.degree if cfg.degree is not None else robot.degree
    model = RobotModel(robot)
    ik = IKSolver(model)
    planner = Planner(robot.limits, degree=degree, control_hz=robot.control_hz)
    R0, p0 = model.fk_rp(robot.home)
    dt_req = 1.0 / cfg.rate
    n = cfg.waypoints
    rng = np.random.default_rng(cfg.seed + 2)
    dt_ctrl = 1.0 / robot.control_hz
    init = np.zeros((3, robot.dof))
    init[0] = robot.home
    traj = None
    rows: dict[str, list[float]] = {k: [] for k in ("ik", "plan", "qp", "request", "baseline")}
    unbound: list[bool] = []  # per timed request: no limit bound (nothing applied, every joint fast)
    paths: dict[str, int] = {}
    applied: dict[str, int] = {}
    base_status: dict[str, int] = {}
    ours_err: list[float] = []
    base_err: list[float] = []
    recorded: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for k in range(WARMUP + cfg.samples):
        # the switch tick: the client's send time rounded up to the robot's control grid
        t_k = np.ceil((k * dt_req) / dt_ctrl - 1e-9) * dt_ctrl
        D = np.full(n, dt_req) if jitter == 0.0 else dt_req * rng.uniform(1 - jitter, 1 + jitter, n)
        state = init if traj is None else traj.state_at(t_k)[:3]
        times = t_k + np.cumsum(D)
        targets = [(R0, _target(float(ti), p0)) for ti in times]
        t0 = time.perf_counter()
        W = ik.solve_path(targets, state[0])
        t1 = time.perf_counter()
        sol = planner.solve(state, W, D, start_time=t_k, policy="tail")
        t2 = time.perf_counter()
        if not sol.found:
            raise WosplanError(f"bench request {k} was not planned: {sol.error}")
        traj = sol.trajectory
        if k < WARMUP:
            continue
        rows["ik"].append((t1 - t0) * 1e3)
        rows["plan"].append((t2 - t1) * 1e3)
        rows["request"].append((t2 - t0) * 1e3)
        rows["qp"].append(sol.timing["solve_ms"])
        paths[sol.path] = paths.get(sol.path, 0) + 1
        unbound.append(sol.applied == "none" and sol.path == "fast")
        applied[sol.applied] = applied.get(sol.applied, 0) + 1
        ours_err.append(sol.waypoint_error)
        recorded.append((state, W, sol.durations))
    out = {
        "robot": robot.id,
        "dof": robot.dof,
        "degree": degree,
        "control_hz": robot.control_hz,
        "rows": rows,
        "unbound": unbound,
        "path_counts": paths,
        "applied_counts": applied,
        "cache_misses": planner.cache_misses,
        "waypoint_error_max": float(max(ours_err)),
    }
    if not baseline:
        return out
    # a pass of its own: interleaved with ours, the baseline's fresh OSQP set-ups evict our caches
    # and inflate our p50 ~2.5x, which no daemon request sees (docs/history.md)
    base = PaperBaselinePlanner(robot.limits, degree=degree, control_hz=robot.control_hz)
    for state, W, D in recorded:
        t0 = time.perf_counter()
        bsol = base.plan(state, W, D)
        rows["baseline"].append((time.perf_counter() - t0) * 1e3)
        for s in bsol.statuses:
            base_status[s] = base_status.get(s, 0) + 1
        base_err.append(bsol.waypoint_error(W))
    out.update(
        baseline_status_counts=base_status,
        baseline_waypoint_error_max=float(max(base_err)),
        baseline_waypoint_error_p50=float(np.median(base_err)),
    )
    return out


def _ruckig(cfg: QPBenchConfig, robot_id: str, degree: int) -> dict[str, Any] | None:
    """Rest-to-rest single targets: ruckig against Planner.solve (N = 1). None without ruckig.

    Ruckig finds the time-optimal duration itself; ours is given one. ``ours``: each target with its
    own smallest feasible duration (found once by ``stretch``, outside the timing), so every solve
    builds its QP structure, as a fresh single-target request does. ``ours_cached``: every target
    with one common duration, so every solve is a cache hit (the solve alone).
    """
    if cfg.ruckig_samples == 0:
        return None
    try:
        import ruckig
    except ImportError:
        return None
    from wosplan.planning.planner import Planner

    robot = robot_config(robot_id)
    lim = robot.limits
    dof = robot.dof
    j_max = lim.j_max if lim.j_max is not None else 50.0 * lim.a_max
    rng = np.random.default_rng(cfg.seed)
    span = lim.q_max - lim.q_min
    lo, hi = lim.q_min + 0.25 * span, lim.q_max - 0.25 * span
    otg = ruckig.Ruckig(dof)
    inp = ruckig.InputParameter(dof)
    out = ruckig.Trajectory(dof)
    inp.max_velocity = lim.v_max.tolist()
    inp.max_acceleration = lim.a_max.tolist()
    inp.max_jerk = j_max.tolist()
    planner = Planner(lim, degree=degree, control_hz=robot.control_hz)
    m = cfg.ruckig_samples
    cases = []
    for _ in range(m):
        q0, q1 = rng.uniform(lo, hi), rng.uniform(lo, hi)
        init = np.zeros((3, dof))
        init[0] = q0
        # ours needs a duration: the smallest feasible one (stretch, once, outside the timing)
        found = planner.solve(init, q1[None, :], np.array([1.0]), policy="stretch")
        cases.append((q0, q1, init, found.durations.copy()))
    # one common duration for every target, the longest any needs: every solve hits the cache
    D_common = np.array([max(float(c[3][0]) for c in cases)])
    t_r, t_o, t_c, r_dur, o_dur = [], [], [], [], []
    for q0, q1, init, Dq in cases:
        inp.current_position = q0.tolist()
        inp.current_velocity = [0.0] * dof
        inp.current_acceleration = [0.0] * dof
        inp.target_position = q1.tolist()
        t0 = time.perf_counter()
        res = otg.calculate(inp, out)
        t1 = time.perf_counter()
        sol = planner.solve(init, q1[None, :], Dq)
        t2 = time.perf_counter()
        sol_c = planner.solve(init, q1[None, :], D_common)
        t3 = time.perf_counter()
        if res not in (ruckig.Result.Working, ruckig.Result.Finished) or not (sol.found and sol_c.found):
            continue
        t_r.append((t1 - t0) * 1e3)
        t_o.append((t2 - t1) * 1e3)
        t_c.append((t3 - t2) * 1e3)
        r_dur.append(out.duration)
        o_dur.append(float(Dq.sum()))
    if not t_r:
        return None
    rs, os_, cs = summarize(t_r), summarize(t_o), summarize(t_c)
    return {
        "dof": dof,
        "samples": len(t_r),
        "jerk_limit": "configured" if lim.j_max is not None else "50 x a_max (none configured)",
        "ruckig_p50_ms": rs["p50_ms"],
        "ruckig_p99_ms": rs["p99_ms"],
        "ours_p50_ms": os_["p50_ms"],
        "ours_p99_ms": os_["p99_ms"],
        "ratio_p50": os_["p50_ms"] / rs["p50_ms"],
        "ours_cached_p50_ms": cs["p50_ms"],
        "ratio_cached_p50": cs["p50_ms"] / rs["p50_ms"],
        "ruckig_duration_p50_s": float(np.median(r_dur)),
        "ours_duration_p50_s": float(np.median(o_dur)),
    }


def _binding_cases(cfg: QPBenchConfig, robot, degree: int) -> list[tuple[np.ndarray, ...]]:
    """(initial state, waypoints, durations, the shortest feasible durations) of requests where a
    limit binds (module docstring)."""
    from wosplan.planning.planner import Planner

    lim, dof = robot.limits, robot.dof
    # the exact active set finds each case's shortest feasible durations, whatever the default
    planner = Planner(lim, degree=degree, control_hz=robot.control_hz, qp_solver="active-set")
    rng = np.random.default_rng(cfg.seed + 1)
    cases = []
    for _ in range(50 * cfg.binding_samples):
        if len(cases) == cfg.binding_samples:
            break
        N = int(rng.integers(1, 6))
        q0 = np.clip(robot.home + rng.uniform(-0.3, 0.3, dof), lim.q_min + 0.05, lim.q_max - 0.05)
        steps = np.cumsum(rng.uniform(-0.6, 0.6, (N, dof)), axis=0)
        W = np.clip(q0 + steps, lim.q_min + 0.01, lim.q_max - 0.01)
        D = rng.uniform(0.2, 0.6, N)
        init = np.zeros((3, dof))
        init[0] = q0
        # the scale the equality optimum needs (fast-path trials) and the one the QP needs
        a_fast = planner.fast_min_scale(init, W, D)
        sol = planner.solve(init, W, D, policy="stretch")
        if a_fast is None or not sol.found or a_fast < sol.scale * 1.01:
            continue
        cases.append((init, W, D * sol.scale * rng.uniform(1.002, a_fast / sol.scale), D * sol.scale))
    return cases


def _binding(cfg: QPBenchConfig, robot_id: str, degree: int) -> dict[str, Any] | None:
    """Binding-limit requests: the default solver (OSQP) against the active set, and refusals
    (module docstring)."""
    if cfg.binding_samples == 0:
        return None
    from wosplan.planning.baseline import PaperBaselinePlanner
    from wosplan.planning.planner import DEFAULT_QP_SOLVER, Planner

    robot = robot_config(robot_id)
    cases = _binding_cases(cfg, robot, degree)
    if not cases:
        return None
    out: dict[str, Any] = {"samples": len(cases)}

    def timed(scale: float = 1.0, qp_solver: str = DEFAULT_QP_SOLVER, refused: bool = False):
        """Each case solved once by a fresh planner (``refused``: 5 % faster than feasible):
        (times [ms], solutions)."""
        planner = Planner(robot.limits, degree=degree, control_hz=robot.control_hz, qp_solver=qp_solver)
        times, sols = [], []
        for init, W, D, D_min in cases:
            Dr = D_min / 1.05 if refused else D * scale
            t0 = time.perf_counter()
            sols.append(planner.solve(init, W, Dr, policy="reject"))
            times.append((time.perf_counter() - t0) * 1e3)
        return times, sols

    # the same requests again, twice, each with a fresh planner and a 1e-9 change of scale (new
    # structures; only the shared duration-ratio cores are warm): a request's median of the three
    # runs is its deterministic cost, which a hiccup of a shared VM does not reach
    runs = [timed(1.0 + 1e-9 * rep)[0] for rep in range(1, BINDING_REPEATS)]
    out["default"] = DEFAULT_QP_SOLVER
    for solver in ("osqp", "active-set"):
        times, sols = timed(qp_solver=solver)
        used: dict[str, int] = {}
        for sol in sols:
            for p in sol.joint_paths:
                used[p] = used.get(p, 0) + 1
        out[solver] = {**summarize(times), "found": sum(s.found for s in sols), "joint_paths": used}
        if solver == DEFAULT_QP_SOLVER:
            out["median of runs"] = summarize(np.median(np.array([times, *runs]), axis=0).tolist())
    times, sols = timed(refused=True)
    out["refused"] = {**summarize(times), "refused": sum(not s.found for s in sols)}
    out["osqp_over_active_set_p50"] = out["osqp"]["p50_ms"] / out["active-set"]["p50_ms"]
    # the paper's method on the same requests, in a pass of its own (as for the stream)
    base = PaperBaselinePlanner(robot.limits, degree=degree, control_hz=robot.control_hz)
    times = []
    for init, W, D, _ in cases:
        t0 = time.perf_counter()
        base.plan(init, W, D)
        times.append((time.perf_counter() - t0) * 1e3)
    out["baseline"] = summarize(times)
    out["baseline_over_default_p50"] = out["baseline"]["p50_ms"] / out[DEFAULT_QP_SOLVER]["p50_ms"]
    return out


def run(cfg: QPBenchConfig) -> dict[str, Any]:
    """Run the bench; every figure in one JSON-able dict (timings in ms, errors in rad)."""
    cfg.check()
    from wosplan.planning.blas import limit_blas_threads

    limit_blas_threads(1)  # as the daemon runs (planning/blas.py)
    s = _stream(cfg)
    rows = s.pop("rows")
    stats = {k: summarize(v) for k, v in rows.items()}
    plan, base = stats["plan"], stats["baseline"]
    result: dict[str, Any] = {
        "bench": "qp",
        "machine": machine_info(),
        "scenario": {
            "robot": s["robot"],
            "dof": s["dof"],
            "degree": s["degree"],
            "control_hz": s["control_hz"],
            "rate_hz": cfg.rate,
            "waypoints": cfg.waypoints,
            "duration_s": 1.0 / cfg.rate,
            "target": f"circle r = {RADIUS * 100:g} cm in y-z, {WOBBLE * 100:g} cm x wobble, "
            f"{PERIOD:g} s per lap (~{2 * np.pi * RADIUS / PERIOD * 100:.1f} cm/s), home orientation",
            "on_infeasible": "tail",
            "warmup": WARMUP,
        },
        "samples": cfg.samples,
        "min_ms": plan["min_ms"],
        "p50_ms": plan["p50_ms"],
        "p90_ms": plan["p90_ms"],
        "p99_ms": plan["p99_ms"],
        "max_ms": plan["max_ms"],
        "plan": plan,
        "request": stats["request"],
        "qp": stats["qp"],
        "ik": stats["ik"],
        "path_counts": s["path_counts"],
        "applied_counts": s["applied_counts"],
        "waypoint_error_max": s["waypoint_error_max"],
        "baseline": base,
        "baseline_p50_ms": base["p50_ms"],
        "baseline_status_counts": s["baseline_status_counts"],
        "baseline_waypoint_error_max": s["baseline_waypoint_error_max"],
        "baseline_waypoint_error_p50": s["baseline_waypoint_error_p50"],
        "speedup_p50": base["p50_ms"] / plan["p50_ms"],
        "new_durations": _new_durations(cfg),
        "ruckig": _ruckig(cfg, s["robot"], s["degree"]),
        "binding": _binding(cfg, s["robot"], s["degree"]),
        "cache_misses": s["cache_misses"],
        "_histogram_ms": rows["plan"],
        "_baseline_ms": rows["baseline"],
        "_qp_ms": rows["qp"],
    }
    result["targets"] = _targets(result)
    return result


#: times each binding request is planned by the default solver (a fresh planner each time)
BINDING_REPEATS = 3

#: jitter of the new-durations stream: each duration 1/rate x U(1 - j, 1 + j)
NEW_DURATIONS_JITTER = 0.2


def _new_durations(cfg: QPBenchConfig) -> dict[str, Any]:
    """The same stream with new durations in every request (no structure reused): issue 3's
    "p50 <= 0.15 ms, p99 <= 0.5 ms ... including building the problem, when no limit binds"."""
    s = _stream(cfg, jitter=NEW_DURATIONS_JITTER, baseline=False)
    rows = s["rows"]
    # the issue's target is for requests where no limit binds: those whose policy applied nothing
    # and whose joints all took the fast path (a stream's stop segment sometimes needs the tail)
    free = [t for t, ok in zip(rows["plan"], s["unbound"], strict=True) if ok]
    return {
        "jitter": NEW_DURATIONS_JITTER,
        "plan": summarize(rows["plan"]),
        "plan_unbound": summarize(free) if free else None,
        "unbound": len(free),
        "qp": summarize(rows["qp"]),
        "path_counts": s["path_counts"],
        "applied_counts": s["applied_counts"],
        "cache_misses": s["cache_misses"],
    }


def _targets(r: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 3's speed targets against this run's figures (goal, measured, met)."""
    out = []

    def add(name: str, goal: float, measured: float | None, note: str) -> None:
        if measured is not None:
            out.append({"name": name, "goal_ms": goal, "measured_ms": measured, "met": measured <= goal,
                         "note": note})

    add("durations seen before, p50", 0.05, r["plan"]["p50_ms"], "the stream above (one set of durations)")
    nd = r["new_durations"]
    free = nd["plan_unbound"]
    total = nd["plan"]["n"]
    note = f"the new-durations stream: the {nd['unbound']} of {total} requests where no limit bound"
    add("new durations, no limit binds, p50", 0.15, None if free is None else free["p50_ms"], note)
    add("new durations, no limit binds, p99", 0.5, None if free is None else free["p99_ms"], note)
    bd = r["binding"]
    add("limits bind, p99", 5.0, None if bd is None else bd[bd["default"]]["p99_ms"],
        "binding limits, the default solver")
    add("limits bind, p99 of per-request medians", 5.0,
        None if bd is None else bd["median of runs"]["p99_ms"],
        f"each binding request timed {BINDING_REPEATS} times")
    add("paper's Fig. 4 setup on a desktop, p50", 0.5, r["plan"]["p50_ms"], "this machine, not a desktop")
    return out


def format_text(r: dict[str, Any]) -> str:
    """The human-readable report of :func:`run`'s result."""
    m, sc = r["machine"], r["scenario"]
    lines = [
        f"wosplan bench qp - {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, "
        f"scipy {m['scipy']}, osqp {m['osqp']}",
        f"robot {sc['robot']} ({sc['dof']} joints), L = {sc['degree']}, control {sc['control_hz']:g} Hz; "
        f"{sc['waypoints']} waypoints x {sc['duration_s'] * 1e3:g} ms sent at {sc['rate_hz']:g} Hz; "
        f"target: {sc['target']}; on_infeasible {sc['on_infeasible']}",
        f"{r['samples']} timed requests after {sc['warmup']} warm-up",
        "",
        summary_header(),
        format_summary("plan (Planner.solve)", r["plan"]),
        format_summary("QP alone (solve_ms)", r["qp"]),
        format_summary("IK", r["ik"]),
        format_summary("request (IK + plan)", r["request"]),
        format_summary("paper baseline", r["baseline"]),
        "",
        f"paths {r['path_counts']}, policy applied {r['applied_counts']}, structures built "
        f"{r['cache_misses']} (durations seen before: the rest hit the cache)",
        f"speedup at p50 vs the paper baseline: {r['speedup_p50']:.1f}x "
        f"(baseline OSQP statuses {r['baseline_status_counts']})",
        f"waypoint error max: ours {r['waypoint_error_max']:.2e} rad, baseline "
        f"{r['baseline_waypoint_error_max']:.2e} rad (p50 {r['baseline_waypoint_error_p50']:.2e})",
    ]
    rk = r["ruckig"]
    if rk is None:
        lines.append("ruckig: not run (--ruckig-samples 0, or not installed: pip install wosplan[bench])")
    else:
        lines.append(
            f"ruckig, {rk['dof']}-joint rest-to-rest ({rk['samples']} targets, jerk {rk['jerk_limit']}): "
            f"ruckig p50 {rk['ruckig_p50_ms'] * 1e3:.1f} us, ours p50 {rk['ours_p50_ms'] * 1e3:.1f} us "
            f"-> ours/ruckig {rk['ratio_p50']:.1f}x; with a cached structure ours p50 "
            f"{rk['ours_cached_p50_ms'] * 1e3:.1f} us -> {rk['ratio_cached_p50']:.1f}x "
            f"(durations p50: ruckig {rk['ruckig_duration_p50_s']:.3f} s, "
            f"ours {rk['ours_duration_p50_s']:.3f} s)"
        )
    nd = r["new_durations"]
    lines += [
        "",
        f"new durations: the same stream, each duration x U(1 - {nd['jitter']:g}, 1 + {nd['jitter']:g}) "
        "in every request (as a timestamped stream's), so every request builds its structure:",
        summary_header(),
        format_summary("plan (Planner.solve)", nd["plan"]),
        format_summary("QP alone (solve_ms)", nd["qp"]),
        f"paths {nd['path_counts']}, policy applied {nd['applied_counts']}, structures built "
        f"{nd['cache_misses']}; the targets below use the {nd['unbound']} requests where no limit bound",
    ]
    bd = r["binding"]
    if bd is not None:

        def named(solver: str) -> str:
            return f"{solver} (default)" if solver == bd["default"] else solver

        lines += [
            "",
            f"binding limits: {bd['samples']} requests with new durations, a limit binding on at least "
            "one joint (Planner.solve, reject):",
            summary_header(),
            format_summary(named("osqp"), bd["osqp"]),
            format_summary(f"  median of {BINDING_REPEATS} runs", bd["median of runs"]),
            format_summary(named("active-set"), bd["active-set"]),
            format_summary("refused (5 % too fast)", bd["refused"]),
            format_summary("paper baseline", bd["baseline"]),
            f"found: osqp {bd['osqp']['found']}, active-set {bd['active-set']['found']}; "
            f"refused {bd['refused']['refused']}; osqp / active-set at p50: "
            f"{bd['osqp_over_active_set_p50']:.2f}x; joint answers by solver: osqp "
            f"{bd['osqp']['joint_paths']}, active-set {bd['active-set']['joint_paths']}",
        ]
    lines += ["", "targets (issue 3):"]
    for t in r["targets"]:
        lines.append(
            f"  {t['name']}: goal {t['goal_ms']:g} ms, measured {t['measured_ms']:.3f} ms, "
            f"{'met' if t['met'] else 'MISSED'} ({t['note']})"
        )
    lines += ["", "plan time histogram:", histogram_text(r["_histogram_ms"])]
    return "\n".join(lines)


def write_plot(r: dict[str, Any], path: str) -> None:
    """A histogram PNG like the paper's Fig. 4 (needs matplotlib: ``pip install wosplan[plot]``)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ValidationError(
            "--plot needs matplotlib (pip install wosplan[plot])", field="plot"
        ) from exc
    fig, ax = plt.subplots(figsize=(7, 4))
    data = [("plan (Planner.solve)", r["_histogram_ms"]), ("QP alone", r["_qp_ms"]),
            ("paper baseline", r["_baseline_ms"])]
    lo = max(min(min(v) for _, v in data), 1e-3)
    hi = max(max(v) for _, v in data)
    bins = np.geomspace(lo, hi * 1.01, 60)
    for name, v in data:
        ax.hist(v, bins=bins, histtype="step", linewidth=1.5, label=name)
    ax.set_xscale("log")
    ax.set_xlabel("time per request [ms]")
    ax.set_ylabel("requests")
    sc = r["scenario"]
    ax.set_title(f"{sc['robot']}: {sc['waypoints']} waypoints at {sc['rate_hz']:g} Hz, L = {sc['degree']} "
                 f"({r['machine']['cpu']})", fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def public(r: dict[str, Any]) -> dict[str, Any]:
    """The result without the raw sample arrays (keys starting with ``_``)."""
    return {k: v for k, v in r.items() if not k.startswith("_")}


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Register ``qp`` on a bench sub-parser set."""
    p = sub.add_parser("qp", help="time the planner QP like the paper's Fig. 4",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", default="ur5", help="robot id of the default cell (default ur5)")
    p.add_argument("--samples", type=int, default=400, help="timed requests (default 400)")
    p.add_argument("--waypoints", type=int, default=5, help="waypoints per request (default 5)")
    p.add_argument("--degree", type=int, default=5, help="polynomial degree L (default 5)")
    p.add_argument("--rate", type=float, default=20.0, help="client request rate [Hz] (default 20)")
    p.add_argument("--ruckig-samples", type=int, default=1000,
                   help="rest-to-rest targets timed against ruckig (0 skips; default 1000)")
    p.add_argument("--binding-samples", type=int, default=100,
                   help="binding-limit requests, OSQP (default solver) vs active set (0 skips; default 100)")
    p.add_argument("--seed", type=int, default=0, help="RNG seed")
    p.add_argument("--json", action="store_true", help="print one JSON object with every figure")
    p.add_argument("--plot", metavar="FILE.png", help="write a histogram PNG like Fig. 4")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of ``wosplan bench qp``; returns the exit code."""
    cfg = QPBenchConfig(
        robot=args.robot,
        samples=args.samples,
        waypoints=args.waypoints,
        degree=args.degree,
        rate=args.rate,
        ruckig_samples=args.ruckig_samples,
        binding_samples=args.binding_samples,
        seed=args.seed,
    )
    try:
        r = run(cfg)
        if args.plot:
            write_plot(r, args.plot)
    except WosplanError as exc:
        print(f"wosplan bench qp: {exc.message}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(public(r), indent=2))
    else:
        print(format_text(r))
        if args.plot:
            print(f"\nplot written to {args.plot}")
    return 0
