"""Straight Cartesian segments with a deviation bound: the ``"path": {"mode": "linear"}`` option.

The default (``joint``) interpolates in joint space between the IK solutions of the waypoints, so
the TCP bows away from the segment a user drew. In ``linear`` mode the daemon instead:

1. marches along each segment (position on the straight line, orientation by slerp, both at the
   same fraction ``u`` of the segment's length) and solves IK pose after pose, each seeded by the
   previous one. A step is accepted when the joint-space chord to the next pose stays within half
   the bound (FK at its midpoint) and no joint turns more than :data:`MAX_JOINT_STEP`; otherwise it
   is halved. A pose that IK cannot reach, or a step that still fails at :data:`MIN_STEP` (a
   singularity or another IK branch on the way), is refused as ``unreachable`` naming the segment
   and the fraction along it;
2. times every accepted pose by a time law ``u(t)`` per segment that reaches each user waypoint at
   its own time: a quintic Hermite with zero acceleration at the waypoints, at rest where the path
   starts or ends or turns a corner, and passing through collinear waypoints at the harmonic mean
   of the two segments' mean speeds (which keeps ``u`` monotone: no overshoot along the line);
3. plans through all of them with the robot's :class:`~wosplan.planning.planner.Planner` (the same
   QP, limits and ``on_infeasible`` policy), then evaluates the planned trajectory at every control
   tick and halfway between ticks, computes FK and measures each sample's distance to its
   segment (position: to the straight segment; orientation: to the slerp arc). Where a sample is
   out of bounds, a pose is inserted halfway (in time) between the two planned poses around it and
   the plan is repeated, up to :data:`MAX_REFINEMENTS` rounds; if the bound is still not met the
   request is refused with ``infeasible`` (``details.limit`` ``max_deviation`` or ``max_rotation``).
   The check runs :data:`CHECK_CHUNK` samples at a time; a motion that needs more than
   :data:`MAX_CHECK_SAMPLES` is refused up front (``invalid_request`` on ``path``). All rounds plan
   and check from one :class:`~wosplan.planning.budget.Budget` (the planner's ``work_budget`` and
   ``deadline_s``): once it is out the request is refused with ``infeasible``, ``limit`` ``budget``.

The first segment runs from the TCP pose at the switch tick when the arm is at rest there. From a
moving start it is an unbounded joint-space blend, and the bound applies from the first waypoint
on. Inserted poses are capped so that a request never plans more waypoints than a client may send
(``ServiceLimits.max_waypoints``), and at most one per control period.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from wosplan.errors import (
    BranchJumpError,
    InfeasibleError,
    KinematicsError,
    ValidationError,
)
from wosplan.kinematics.ik import IKSolver
from wosplan.kinematics.model import RobotModel
from wosplan.planning.budget import Budget
from wosplan.planning.planner import Planner, Solution
from wosplan.planning.policies import MAX_SCALE
from wosplan.service.offload import PlanWorker

__all__ = [
    "DEFAULT_MAX_DEVIATION",
    "DEFAULT_MAX_ROTATION",
    "DEVIATION_RANGE",
    "MAX_CHECK_SAMPLES",
    "PATH_MODES",
    "ROTATION_RANGE",
    "LinearPaths",
    "PathOptions",
]

PATH_MODES = ("joint", "linear")
#: Default position bound [m] and orientation bound [rad] of ``linear`` mode.
DEFAULT_MAX_DEVIATION = 0.0005
DEFAULT_MAX_ROTATION = 0.005
#: Accepted ranges (inclusive): below 10 µm / 0.1 mrad the IK tolerance and float noise matter.
DEVIATION_RANGE = (1e-5, 1.0)
ROTATION_RANGE = (1e-4, math.pi)
#: Largest joint change between consecutive poses of the march [rad].
MAX_JOINT_STEP = 0.2
#: Smallest march step, in units of the segment metric [m] (0.1 mm, or 1 mrad at the default ratio):
#: a step that still breaks the chord or joint-step test there is a discontinuity of IK.
MIN_STEP = 1e-4
#: IK attempts of the march per waypoint of the request cap (bounds the work of one request).
MARCH_TRIALS_PER_WAYPOINT = 4
#: The march (and the poses added later) asks the IK's interrupt hook once per this many IK calls
#: (~0.15 ms each: a stop waits ~20 ms at most).
INTERRUPT_EVERY = 128
#: Share of the bound the joint-space chord between consecutive poses may use.
CHORD_SHARE = 0.5
#: Largest direction change [rad] at a waypoint that the path passes through without stopping.
CORNER_ANGLE = 0.02
#: Largest gap between planned poses, as a share of its segment's duration, in a segment that
#: starts or ends at rest.
STOP_GAP_SHARE = 1.0 / 8.0
#: Rounds of "insert where the check fails, plan again".
MAX_REFINEMENTS = 8
#: Samples of the deviation check one round may take (two per control tick of the motion, 300 s at
#: 100 Hz): a longer linear request is refused up front, before the IK march.
MAX_CHECK_SAMPLES = 60_000
#: Samples the check evaluates at once (trajectory samples, FK, distances): its memory stays this
#: size whatever the motion's length.
CHECK_CHUNK = 2048
#: What one checked sample is charged to the request's budget, in row-iterations
#: (:mod:`wosplan.planning.budget`, ~25 ns each): its FK and distances take ~10 µs.
CHECK_SAMPLE_WORK = 400
#: Velocities [rad/s] and accelerations [rad/s²] below which the reference counts as at rest.
_REST_V = 1e-6
_REST_A = 1e-4


@dataclass(frozen=True)
class PathOptions:
    """How the TCP moves between Cartesian waypoints.

    mode: ``joint`` (default: joint-space interpolation) or ``linear`` (straight segments).
    max_deviation: largest distance [m] of the planned TCP from its straight segment (``linear``).
    max_rotation: largest angle [rad] of the planned TCP orientation from its slerp arc (``linear``).
    """

    mode: str = "joint"
    max_deviation: float = DEFAULT_MAX_DEVIATION
    max_rotation: float = DEFAULT_MAX_ROTATION

    @classmethod
    def parse(cls, obj: Any) -> PathOptions:
        """``None``, a PathOptions or a ``{"mode", "max_deviation", "max_rotation"}`` mapping, checked.

        Raises ValidationError naming the field (``path.mode`` ...) and what is accepted.
        """
        if obj is None:
            return cls()
        if isinstance(obj, PathOptions):
            values = dataclasses.asdict(obj)
        elif isinstance(obj, Mapping):
            unknown = sorted(set(obj) - {"mode", "max_deviation", "max_rotation"})
            if unknown:
                raise ValidationError(
                    f"path.{unknown[0]}: unknown key; accepted: mode, max_deviation, max_rotation",
                    field=f"path.{unknown[0]}",
                )
            values = {**dataclasses.asdict(cls()), **obj}
        else:
            raise ValidationError(
                f"path must be an object {{mode, max_deviation, max_rotation}}, got {type(obj).__name__}",
                field="path",
            )
        if values["mode"] not in PATH_MODES:
            raise ValidationError(
                f"path.mode is {values['mode']!r}; accepted: 'joint' or 'linear'", field="path.mode"
            )
        for name, (lo, hi), unit in (
            ("max_deviation", DEVIATION_RANGE, "m"),
            ("max_rotation", ROTATION_RANGE, "rad"),
        ):
            v = values[name]
            if isinstance(v, bool) or not isinstance(v, int | float) or not (lo <= v <= hi):
                raise ValidationError(
                    f"path.{name} is {v!r}; accepted: a number in [{lo:g}, {hi:g}] [{unit}]",
                    field=f"path.{name}",
                    value=v if isinstance(v, int | float) else None,
                    lower=lo,
                    upper=hi,
                )
        return cls(str(values["mode"]), float(values["max_deviation"]), float(values["max_rotation"]))


# -- geometry ----------------------------------------------------------------------------------------
@dataclass
class _Segment:
    """One straight segment from pose a to pose b, and the poses accepted along it."""

    pa: np.ndarray
    Ra: np.ndarray
    pb: np.ndarray
    Rb: np.ndarray
    bounded: bool
    dp: np.ndarray = dataclasses.field(init=False)
    w: np.ndarray = dataclasses.field(init=False)  # rotation vector of Ra^T Rb (local)
    chord: np.ndarray = dataclasses.field(init=False)  # (dp, scale * world rotation vector)
    length: float = 0.0
    us: list[float] = dataclasses.field(default_factory=list)  # fractions of the accepted poses
    qs: list[np.ndarray] = dataclasses.field(default_factory=list)

    def finish(self, scale: float) -> None:
        self.dp = self.pb - self.pa
        self.w = pin.log3(self.Ra.T @ self.Rb)
        self.chord = np.concatenate((self.dp, scale * (self.Ra @ self.w)))
        self.length = float(np.linalg.norm(self.chord))

    def pose(self, u: float) -> tuple[np.ndarray, np.ndarray]:
        return self.Ra @ pin.exp3(u * self.w), self.pa + u * self.dp

    def quaternions(self) -> tuple[np.ndarray, np.ndarray]:
        qa = _quat(self.Ra)
        qb = _quat(self.Rb)
        return qa, (qb if qa @ qb >= 0 else -qb)


def _quat(R: np.ndarray) -> np.ndarray:
    q = pin.Quaternion(R)
    return np.array([q.x, q.y, q.z, q.w])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na < 1e-12 or nb < 1e-12:
        return math.pi
    return math.acos(max(-1.0, min(1.0, float(a @ b) / (na * nb))))


# -- time law ----------------------------------------------------------------------------------------
def _law(tau: np.ndarray, m0: float, m1: float) -> np.ndarray:
    """Quintic Hermite u(τ) on [0, 1]: u(0) = 0, u(1) = 1, slopes m0, m1 (in units of the mean
    slope), zero second derivatives at both ends. Monotone for 0 <= m0, m1 <= 2."""
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    t5 = t4 * tau
    return (
        (10 * t3 - 15 * t4 + 6 * t5)
        + m0 * (tau - 6 * t3 + 8 * t4 - 3 * t5)
        + m1 * (-4 * t3 + 7 * t4 - 3 * t5)
    )


def _law_slope(tau: np.ndarray, m0: float, m1: float) -> np.ndarray:
    """du/dτ of :func:`_law`."""
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    return (
        30 * t2 * (1 - tau) ** 2
        + m0 * (1 - 18 * t2 + 32 * t3 - 15 * t4)
        + m1 * (-12 * t2 + 28 * t3 - 15 * t4)
    )


_TAU_GRID = np.linspace(0.0, 1.0, 513)


def _law_inverse(u: np.ndarray, m0: float, m1: float) -> np.ndarray:
    """τ with u(τ) = u: interpolation on a grid of the monotone law, polished by Newton steps."""
    tau = np.interp(u, _law(_TAU_GRID, m0, m1), _TAU_GRID)
    for _ in range(3):
        slope = _law_slope(tau, m0, m1)
        step = np.where(slope > 1e-9, (_law(tau, m0, m1) - u) / np.maximum(slope, 1e-9), 0.0)
        tau = np.clip(tau - step, 0.0, 1.0)
    return tau


def _quats(R: np.ndarray) -> np.ndarray:
    """Unit quaternions [x, y, z, w] of rotation matrices (n, 3, 3), vectorised (Shepperd)."""
    m = R
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack(
        [
            np.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1], 1 + tr], 1),
            np.stack(
                [
                    1 + 2 * m[:, 0, 0] - tr,
                    m[:, 0, 1] + m[:, 1, 0],
                    m[:, 0, 2] + m[:, 2, 0],
                    m[:, 2, 1] - m[:, 1, 2],
                ],
                1,
            ),
            np.stack(
                [
                    m[:, 0, 1] + m[:, 1, 0],
                    1 + 2 * m[:, 1, 1] - tr,
                    m[:, 1, 2] + m[:, 2, 1],
                    m[:, 0, 2] - m[:, 2, 0],
                ],
                1,
            ),
            np.stack(
                [
                    m[:, 0, 2] + m[:, 2, 0],
                    m[:, 1, 2] + m[:, 2, 1],
                    1 + 2 * m[:, 2, 2] - tr,
                    m[:, 1, 0] - m[:, 0, 1],
                ],
                1,
            ),
        ],
        1,
    )  # (n, 4 candidates, 4): each is 4·q·(its largest component), well conditioned when it is large
    pick = np.argmax(np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], 1), axis=1)
    q = cand[np.arange(len(m)), pick]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# -- deviation from a segment ------------------------------------------------------------------------
def _position_distance(P: np.ndarray, pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    d = pb - pa
    dd = float(d @ d)
    if dd < 1e-24:
        return np.linalg.norm(P - pa, axis=1)
    u = np.clip((P - pa) @ d / dd, 0.0, 1.0)
    return np.linalg.norm(P - (pa + u[:, None] * d), axis=1)


def _rotation_distance(Q: np.ndarray, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Angle [rad] from unit quaternions Q (n, 4) to the slerp arc qa → qb (qa·qb >= 0)."""
    c = float(qa @ qb)
    e2 = qb - c * qa
    n2 = float(np.linalg.norm(e2))
    if n2 < 1e-12:
        dots = np.abs(Q @ qa)
    else:
        e2 = e2 / n2
        span = math.atan2(float(qb @ e2), float(qb @ qa))
        dots = np.zeros(len(Q))
        for sign in (1.0, -1.0):  # q and -q are the same rotation
            x, y = sign * (Q @ qa), sign * (Q @ e2)
            phi = np.clip(np.arctan2(y, x), 0.0, span)
            dots = np.maximum(dots, np.abs(Q @ qa * np.cos(phi) + Q @ e2 * np.sin(phi)))
    return 2.0 * np.arccos(np.clip(dots, -1.0, 1.0))


def _chunks(n: int, size: int) -> Iterator[tuple[int, int]]:
    """``[lo, hi)`` index ranges of at most ``size`` covering ``range(n)``."""
    for lo in range(0, n, size):
        yield lo, min(n, lo + size)


def _fail_at(exc: KinematicsError, segment: int, fraction: float, waypoint: int | None) -> KinematicsError:
    """The same kind of error, naming the segment and the fraction along it."""
    frm = "the pose at the switch tick" if segment == 0 else f"waypoint {segment - 1}"
    where = f"segment {segment} ({frm} → waypoint {segment}) at fraction {fraction:.4f}"
    details = {k: v for k, v in exc.details.items() if k != "waypoint"}
    inner = exc.message
    if inner.startswith("waypoint ") and ": " in inner:  # IK's own prefix names the wrong thing here
        inner = inner.split(": ", 1)[1]
    details.update(segment=segment, fraction=round(fraction, 6), waypoint=waypoint)
    return type(exc)(f"{where}: the straight segment cannot be followed: {inner}", **details)


class LinearPaths:
    """Plans ``linear``-mode Cartesian moves of one robot (on its planning thread).

    model: the robot model (its own ``pin.Data`` is created here). ik: the robot's IK solver.
    planner: the robot's planner. max_waypoints: the request cap, which bounds the poses planned.
    planner_for: what plans a round of ``n`` poses (the service's choice: its planning child,
    :class:`~wosplan.service.offload.PlanWorker`, for as many poses as it takes a joint request of
    that length, which a stop then ends at once: one OSQP solve of thousands of poses takes
    seconds). None: ``planner``, every round in this process.
    """

    def __init__(
        self,
        model: RobotModel,
        ik: IKSolver,
        planner: Planner,
        max_waypoints: int,
        planner_for: Callable[[int], Planner | PlanWorker] | None = None,
    ) -> None:
        self.model = model
        self.ik = ik
        self.planner = planner
        self.max_waypoints = int(max_waypoints)
        self.planner_for = planner_for
        self._m = model.model
        self._data = model.model.createData()
        self._fid = model.ee_frame_id
        self.dt = 1.0 / planner.control_hz
        self._solves = 0  # IK calls (:meth:`_solve`)

    # -- kinematics ------------------------------------------------------------------------------
    def _fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pin.forwardKinematics(self._m, self._data, q)
        oMf = pin.updateFramePlacement(self._m, self._data, self._fid)
        return oMf.rotation.copy(), oMf.translation.copy()

    def _solve(self, R: np.ndarray, p: np.ndarray, seed: np.ndarray, i: int) -> np.ndarray:
        """One pose's IK (``IKSolver.solve``); every :data:`INTERRUPT_EVERY` calls it asks the IK's
        interrupt hook, as ``solve_path`` does: a march of thousands of poses takes seconds, and a
        stop must not wait for it."""
        self._solves += 1
        interrupt = self.ik.interrupt
        if interrupt is not None and not self._solves % INTERRUPT_EVERY:
            interrupt()
        return self.ik.solve(R, p, seed, index=i)

    def _tcp(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP positions (n, 3) and rotations (n, 3, 3) at joint rows Q (one chunk of the check)."""
        P = np.empty((len(Q), 3))
        Rs = np.empty((len(Q), 3, 3))
        m, data, fid = self._m, self._data, self._fid
        for r, q in enumerate(Q):
            pin.forwardKinematics(m, data, q)
            oMf = pin.updateFramePlacement(m, data, fid)
            P[r] = oMf.translation
            Rs[r] = oMf.rotation
        return P, Rs

    def check_samples(self, duration: float) -> int:
        """Samples the deviation check takes on a motion of ``duration`` [s]: ticks and half ticks."""
        return 2 * math.ceil(duration / self.dt - 1e-9) + 1

    def check_length(self, duration: float) -> None:
        """Refuse (ValidationError on ``path``) a motion too long for the deviation check's cap."""
        n = self.check_samples(duration)
        if n > MAX_CHECK_SAMPLES:
            longest = (MAX_CHECK_SAMPLES - 1) // 2 * self.dt
            raise ValidationError(
                f"path: a {duration:.6g} s linear motion at {1.0 / self.dt:g} Hz needs {n} deviation "
                f"samples, more than the cap of {MAX_CHECK_SAMPLES} ({longest:g} s of motion); send "
                "shorter requests (a motion may follow the previous one) or use joint mode",
                field="path",
                count=n,
                cap=MAX_CHECK_SAMPLES,
                value=float(duration),
                upper=longest,
            )

    def prepare(
        self, targets: Sequence[tuple[np.ndarray, np.ndarray]], state: np.ndarray, options: PathOptions
    ) -> dict[str, Any]:
        """The IK march from ``state`` (3, dof: q, qd, qdd at the switch tick) through ``targets``.

        Raises KinematicsError (``unreachable`` / ``out_of_workspace``) naming segment and fraction.
        """
        q0 = np.array(state[0], dtype=float)
        at_rest = bool(np.abs(state[1]).max() <= _REST_V and np.abs(state[2]).max() <= _REST_A)
        scale = options.max_deviation / options.max_rotation
        R0, p0 = self._fk(q0)
        segs: list[_Segment] = []
        prev_R, prev_p = R0, p0
        for i, (R, p) in enumerate(targets):
            s = _Segment(prev_p, prev_R, np.asarray(p, float), np.asarray(R, float), bounded=at_rest or i > 0)
            s.finish(scale)
            segs.append(s)
            prev_R, prev_p = s.Rb, s.pb
        q = q0
        self._trials = 0
        self._poses = 0
        for i, s in enumerate(segs):
            if s.bounded:
                self._march(i, s, q, options)
            else:
                try:
                    s.qs = [self.ik.solve_path([(s.Rb, s.pb)], q)[0]]
                except KinematicsError as exc:
                    raise _fail_at(exc, 0, 1.0, 0) from None
                s.us = [1.0]
            q = s.qs[-1]
        return {"q0": q0, "at_rest": at_rest, "segments": segs, "options": options}

    def _march(self, i: int, s: _Segment, q: np.ndarray, opt: PathOptions) -> None:
        tol_p = CHORD_SHARE * opt.max_deviation
        tol_r = CHORD_SHARE * opt.max_rotation
        limit = self.ik.settings.max_branch_jump
        if s.length < 1e-12:
            s.us, s.qs = [1.0], [q.copy()]
            return
        min_du = min(1.0, MIN_STEP / s.length)
        u, du = 0.0, 1.0
        while u < 1.0:
            self._trials += 1
            if (
                self._trials > MARCH_TRIALS_PER_WAYPOINT * self.max_waypoints
                or self._poses > self.max_waypoints
            ):
                raise ValidationError(
                    f"segment {i} at fraction {u:.4f}: the straight segments need more poses than the "
                    f"waypoint cap of {self.max_waypoints} allows (or IK steps crawl near a singularity); "
                    "use a larger path.max_deviation / max_rotation or fewer, shorter segments",
                    field="path",
                    segment=i,
                    fraction=round(u, 6),
                    cap=self.max_waypoints,
                )
            du = min(du, 1.0 - u)
            un = 1.0 if u + du >= 1.0 - 1e-12 else u + du
            R, p = s.pose(un)
            try:
                qn = self._solve(R, p, q, i)
            except KinematicsError as exc:
                if du <= min_du:
                    raise _fail_at(exc, i, un, i if un == 1.0 else None) from None
                du *= 0.5
                continue
            jump = np.abs(qn - q)
            ok = float(jump.max()) <= MAX_JOINT_STEP
            if ok:
                Rm, pm = s.pose(0.5 * (u + un))
                Rc, pc = self._fk(0.5 * (q + qn))
                ok = (
                    float(np.linalg.norm(pc - pm)) <= tol_p
                    and float(np.linalg.norm(pin.log3(Rm.T @ Rc))) <= tol_r
                )
            if ok:
                self._poses += 1
                s.us.append(un)
                s.qs.append(qn)
                u, q = un, qn
                du *= 2.0
                continue
            if du > min_du:
                du *= 0.5
                continue
            j = int(np.argmax(jump))
            name = self.model.joint_names[j]
            frm = "the pose at the switch tick" if i == 0 else f"waypoint {i - 1}"
            raise BranchJumpError(
                f"segment {i} ({frm} → waypoint {i}) at fraction {un:.4f}: the straight segment cannot be "
                f"followed: {name} turns {jump[j]:.3f} rad over {du * s.length * 1e3:.3g} mm of the segment "
                "(a singularity or another IK branch on the way); move around it or in joint mode",
                segment=i,
                fraction=round(un, 6),
                joint=j,
                joint_name=name,
                jump=float(jump[j]),
                threshold=min(limit, MAX_JOINT_STEP),
                waypoint=i if un == 1.0 else None,
            )

    # -- timing ----------------------------------------------------------------------------------
    @staticmethod
    def _slopes(segs: list[_Segment], D: np.ndarray, at_rest: bool) -> list[tuple[float, float]]:
        """Time-law end slopes (m0, m1) per segment."""
        n = len(segs)
        v = np.zeros(n + 1)  # speed at node k (k = 0: the start, k = i + 1: waypoint i)
        V = np.array([s.length / d for s, d in zip(segs, D, strict=True)])
        for k in range(1, n):
            a, b = segs[k - 1], segs[k]
            if a.length > 1e-9 and b.length > 1e-9 and _angle(a.chord, b.chord) <= CORNER_ANGLE:
                v[k] = 2.0 / (1.0 / V[k - 1] + 1.0 / V[k])
        # from a moving start, segment 0 (the free blend) counts as the chord from the TCP at the
        # switch tick: a first waypoint in line with the next segment is passed through
        out = []
        for i in range(n):
            if V[i] <= 0:
                out.append((0.0, 0.0))
            else:
                out.append((float(min(2.0, v[i] / V[i])), float(min(2.0, v[i + 1] / V[i]))))
        return out

    def _schedule(self, prep: dict[str, Any], D: np.ndarray) -> tuple[list[dict[str, Any]], np.ndarray]:
        """Dense poses ``[{"seg", "u", "t", "q", "user"}]`` (times from the start) and the user breaks."""
        segs: list[_Segment] = prep["segments"]
        slopes = self._slopes(segs, D, prep["at_rest"])
        T = np.concatenate(([0.0], np.cumsum(D)))
        dt = self.dt
        out: list[dict[str, Any]] = []
        q = prep["q0"]
        for i, s in enumerate(segs):
            m0, m1 = slopes[i]
            us = np.asarray(s.us)
            taus = _law_inverse(us, m0, m1)
            taus[-1] = 1.0
            if s.bounded and (m0 == 0.0 or m1 == 0.0):
                # next to a stop the law is slow, so poses a chord apart are far apart in time and the
                # plan between them would overshoot the stop: no gap longer than STOP_GAP_SHARE · D
                us, taus, qs = self._fill_gaps(i, s, us, taus, q, m0, m1)
            else:
                qs = s.qs
            last_t = T[i]
            for u, tau, qk in zip(us[:-1].tolist(), taus[:-1].tolist(), qs[:-1], strict=True):
                t = T[i] + tau * D[i]
                if t - last_t >= dt and T[i + 1] - t >= dt:
                    out.append({"seg": i, "u": u, "t": t, "q": qk, "user": False})
                    last_t = t
            out.append({"seg": i, "u": 1.0, "t": T[i + 1], "q": s.qs[-1], "user": True})
            q = s.qs[-1]
        return out, T

    def _fill_gaps(self, i: int, s: _Segment, us, taus, q, m0: float, m1: float):
        """Poses added (by the law, IK seeded by the previous pose) where ``taus`` has a gap."""
        u_out, tau_out, q_out = [], [], []
        prev_tau, prev_q = 0.0, q
        for u, tau, qk in zip(us.tolist(), taus.tolist(), s.qs, strict=True):
            k = math.ceil((tau - prev_tau) / STOP_GAP_SHARE - 1e-9)
            for tau_k in (prev_tau + (tau - prev_tau) * np.arange(1, k) / k).tolist():
                u_k = float(_law(np.array([tau_k]), m0, m1)[0])
                if s.length < 1e-12:
                    q_k = prev_q
                else:
                    R, p = s.pose(u_k)
                    try:
                        q_k = self._solve(R, p, prev_q, i)
                    except KinematicsError as exc:
                        raise _fail_at(exc, i, u_k, None) from None
                u_out.append(u_k)
                tau_out.append(tau_k)
                q_out.append(q_k)
                prev_q = q_k
            u_out.append(u)
            tau_out.append(tau)
            q_out.append(qk)
            prev_tau, prev_q = tau, qk
        return np.array(u_out), np.array(tau_out), q_out

    # -- planning --------------------------------------------------------------------------------
    def plan(
        self,
        prep: dict[str, Any],
        state: np.ndarray,
        D: np.ndarray,
        *,
        start_time: float,
        policy: str,
    ) -> tuple[np.ndarray, Solution, dict[str, Any]]:
        """Plan through the prepared segments with user durations ``D`` from the switch tick.

        Returns ``(joint waypoints of the user poses, solution, report)``; the solution's
        ``durations`` are per user segment (its trajectory has the inserted breaks).
        Raises InfeasibleError (limits, the bound not met, or the request's budget spent before it
        was), ValidationError (cap). Every round (plan, check) spends from one budget, the
        planner's ``work_budget`` and ``deadline_s`` for the whole request.
        """
        opt: PathOptions = prep["options"]
        segs: list[_Segment] = prep["segments"]
        n = len(segs)
        D = np.asarray(D, dtype=float)
        self.check_length(float(D.sum()))
        popt = self.planner.options
        budget = Budget(popt.work_budget, popt.deadline_s, time.perf_counter(), self.planner.interrupt)
        slopes = self._slopes(segs, D, prep["at_rest"])
        dense, T = self._schedule(prep, D)
        cap = self.max_waypoints
        quats = [s.quaternions() for s in segs]
        rounds = 0
        dev: dict[str, Any] | None = None
        while True:
            if len(dense) > cap:
                raise ValidationError(
                    f"the straight segments need {len(dense) - n} inserted poses, more than the "
                    f"{cap - n} the waypoint cap of {cap} leaves for this request; use a larger "
                    "path.max_deviation / max_rotation, fewer or shorter segments",
                    field="path",
                    count=len(dense),
                    cap=cap,
                )
            W = np.array([d["q"] for d in dense])
            times = np.array([d["t"] for d in dense])
            Dd = np.diff(np.concatenate(([0.0], times)))
            self._check_speed(state[0], W, Dd, dense, policy)
            if rounds and budget.out():
                raise self._out_of_budget(budget, rounds, len(dense) - n, dev)
            planner = self.planner if self.planner_for is None else self.planner_for(len(W))
            try:
                sol = planner.plan(state, W, Dd, start_time=start_time, policy=policy, budget=budget)
            except InfeasibleError as exc:
                raise self._user_segment_error(exc, dense) from None
            dev = self._check(sol, dense, segs, quats, prep["at_rest"], start_time, opt, budget)
            if dev["stopped"]:
                raise self._out_of_budget(budget, rounds, len(dense) - n, dev)
            bad = dev["bad_k"]
            if not bad.size:
                break
            inserted = self._refine(dense, bad, segs, slopes, T, D, prep["q0"])
            rounds += 1
            if not inserted or rounds > MAX_REFINEMENTS:
                seg, which, value, bound = self._worst(dev, opt)
                raise InfeasibleError(
                    f"segment {seg}: the planned TCP leaves the {which} bound ({value:.3g} > {bound:g}) "
                    f"after {rounds} rounds of inserted poses ({len(dense) - n} inserted); the limits "
                    "or durations do not let it stay that close to the straight segment: allow a larger "
                    f"path.{which} or longer durations",
                    segment=seg,
                    limit=which,
                    value=value,
                    bound=bound,
                    inserted_waypoints=len(dense) - n,
                )
        user = [k for k, d in enumerate(dense) if d["user"]]
        bounds = np.concatenate(([0], np.array(user) + 1))
        D_used = np.add.reduceat(sol.durations, bounds[:-1])
        D_req = np.add.reduceat(sol.requested_durations, bounds[:-1])
        report = {
            "mode": "linear",
            "max_deviation": opt.max_deviation,
            "max_rotation": opt.max_rotation,
            "inserted_waypoints": len(dense) - n,
            "deviation": dev["max_pos"],
            "rotation": dev["max_rot"],
            "checked_samples": dev["samples"],
            "bounded_from": float(start_time if prep["at_rest"] else sol.trajectory.breaks[user[0] + 1]),
            "refinements": rounds,
        }
        sol = dataclasses.replace(sol, durations=D_used, requested_durations=D_req)
        return W[user], sol, report

    @staticmethod
    def _worst(dev: dict[str, Any], opt: PathOptions) -> tuple[int, str, float, float]:
        """(user segment, bound name, value, bound) of the check's worst sample out of bounds."""
        _, pos, rot, seg = dev["worst"]
        which = "max_rotation" if rot / opt.max_rotation > pos / opt.max_deviation else "max_deviation"
        value = float(rot if which == "max_rotation" else pos)
        return seg, which, value, opt.max_rotation if which == "max_rotation" else opt.max_deviation

    @staticmethod
    def _out_of_budget(
        budget: Budget, rounds: int, inserted: int, dev: dict[str, Any] | None
    ) -> InfeasibleError:
        """The answer when the request's budget ran out between or inside the rounds."""
        why = budget.why()
        seg = None if dev is None or dev["worst"] is None else int(dev["worst"][3])
        where = "the path" if seg is None else f"segment {seg}"
        return InfeasibleError(
            f"{where}: the planned TCP was not yet shown within the path bound after {rounds} rounds of "
            f"inserted poses ({inserted} inserted); planning stopped early: {why}; use fewer or shorter "
            "segments, a larger path.max_deviation / max_rotation or longer durations",
            segment=seg,
            limit="budget",
            budget=budget.details(),
            refinements=rounds,
            inserted_waypoints=inserted,
        )

    def _check_speed(self, q0: np.ndarray, W: np.ndarray, D: np.ndarray, dense, policy: str) -> None:
        """Refuse at once what no plan can do: between two consecutive poses a joint's mean velocity
        is a lower bound of its peak, so a mean above ``v_max`` (above ``MAX_SCALE · v_max`` when
        the policy may stretch) cannot be met. The planner's own search would only find that out
        slowly on the many waypoints a line near a singularity brings."""
        v_max = np.asarray(self.planner.limits.v_max, dtype=float)
        mean = np.abs(np.diff(np.vstack((q0, W)), axis=0)) / D[:, None] / v_max
        k, j = np.unravel_index(int(np.argmax(mean)), mean.shape)
        need = float(mean[k, j])
        allowed = 1.0 if policy == "reject" else MAX_SCALE
        if need <= allowed:
            return
        seg = int(dense[k]["seg"])
        name = self.planner.limits.joint_name(int(j))
        raise InfeasibleError(
            f"segment {seg}: {name} would have to move at {need * v_max[j]:.4g} rad/s on average between "
            f"two poses of the straight segment, above its velocity limit {v_max[j]:.4g} rad/s "
            + (
                f"(durations at least {need:.3g}× as long would be needed)"
                if policy == "reject"
                else f"even with every duration {MAX_SCALE:g}× as long"
            ),
            joint=int(j),
            joint_name=name,
            segment=seg,
            planned_segment=int(k),
            limit="velocity",
            value=need * float(v_max[j]),
            bound=float(v_max[j]),
            min_scale=None,
            min_scale_lower_bound=need,
        )

    def _check(
        self, sol, dense, segs, quats, at_rest: bool, start_time: float, opt: PathOptions, budget: Budget
    ) -> dict[str, Any]:
        """FK of the plan at every tick and halfway between ticks, :data:`CHECK_CHUNK` samples at a
        time: the dense segments with a sample out of bounds (``bad_k``), the worst such sample
        ``(excess, pos, rot, user segment)``, the largest deviations and the samples checked. Each
        chunk is paid from ``budget`` first; ``stopped`` is set when it cannot be."""
        traj = sol.trajectory
        breaks = traj.breaks  # (N + 1,)
        dt = self.dt
        n_ticks = math.ceil((traj.end_time - start_time) / dt - 1e-9)
        dense_seg = np.array([d["seg"] for d in dense])
        bounded = np.array([s.bounded for s in segs])
        t_from = -math.inf
        if not at_rest:
            first_user = next(j for j, d in enumerate(dense) if d["user"])
            t_from = breaks[first_user + 1] - 1e-12
        out: dict[str, Any] = {"worst": None, "samples": 0, "max_pos": 0.0, "max_rot": 0.0, "stopped": False}
        bad_k: set[int] = set()
        for lo, hi in _chunks(2 * n_ticks + 1, CHECK_CHUNK):
            ts = np.minimum(start_time + 0.5 * dt * np.arange(lo, hi), traj.end_time)
            k = np.clip(np.searchsorted(breaks, ts, side="right") - 1, 0, len(dense) - 1)  # dense segment
            # a sample at a break belongs to the segment that ends there (both are checked the same)
            keep = bounded[dense_seg[k]] & (ts >= t_from)
            m = int(keep.sum())
            if not m:
                continue
            if budget.left() < m * CHECK_SAMPLE_WORK:
                budget.decline()
                out["stopped"] = True
                break
            budget.charge(m * CHECK_SAMPLE_WORK)
            k = k[keep]
            us = dense_seg[k]
            P, Rs = self._tcp(traj.sample(ts[keep])[:, 0, :])
            quat = _quats(Rs)
            pos = np.empty(m)
            rot = np.empty(m)
            for s in np.unique(us):
                rows = us == s
                seg = segs[int(s)]
                pos[rows] = _position_distance(P[rows], seg.pa, seg.pb)
                qa, qb = quats[int(s)]
                rot[rows] = _rotation_distance(quat[rows], qa, qb)
            out["samples"] += m
            out["max_pos"] = max(out["max_pos"], float(pos.max()))
            out["max_rot"] = max(out["max_rot"], float(rot.max()))
            bad = np.nonzero((pos > opt.max_deviation) | (rot > opt.max_rotation))[0]
            if bad.size:
                bad_k.update(int(v) for v in k[bad])
                excess = np.maximum(pos[bad] / opt.max_deviation, rot[bad] / opt.max_rotation)
                r = int(bad[np.argmax(excess)])
                if out["worst"] is None or float(excess.max()) > out["worst"][0]:
                    out["worst"] = (float(excess.max()), float(pos[r]), float(rot[r]), int(us[r]))
        out["bad_k"] = np.array(sorted(bad_k), dtype=int)
        return out

    def _refine(self, dense, failing: np.ndarray, segs, slopes, T: np.ndarray, D: np.ndarray, q0) -> int:
        """Insert a pose halfway (in time) into each failing dense segment that one period allows."""
        dt = self.dt
        add: list[tuple[int, dict[str, Any]]] = []
        for k in sorted({int(v) for v in failing}):
            t_prev = 0.0 if k == 0 else dense[k - 1]["t"]
            q_prev = q0 if k == 0 else dense[k - 1]["q"]
            t_next = dense[k]["t"]
            tm = 0.5 * (t_prev + t_next)
            if tm - t_prev < dt:
                continue
            i = int(dense[k]["seg"])
            m0, m1 = slopes[i]
            u = float(_law(np.array([(tm - T[i]) / D[i]]), m0, m1)[0])
            R, p = segs[i].pose(u)
            q = self._solve(R, p, q_prev, i)
            if np.abs(q - q_prev).max() > max(MAX_JOINT_STEP, np.abs(dense[k]["q"] - q_prev).max()):
                continue
            add.append((k, {"seg": i, "u": u, "t": tm, "q": q, "user": False}))
        for k, entry in reversed(add):
            dense.insert(k, entry)
        return len(add)

    @staticmethod
    def _user_segment_error(exc: InfeasibleError, dense) -> InfeasibleError:
        """The planner's error with ``segment`` as the user segment (the planned one kept)."""
        k = exc.segment
        if k is None or not 0 <= k < len(dense):
            return exc
        seg = int(dense[k]["seg"])
        exc.details["planned_segment"] = k
        exc.details["segment"] = seg
        exc.segment = seg
        exc.message += f" (planned segment {k} lies in segment {seg}, between inserted poses)"
        exc.args = (exc.message,)
        return exc
