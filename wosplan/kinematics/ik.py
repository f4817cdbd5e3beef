"""Inverse kinematics of the end-effector frame: damped least squares with joint-limit handling.

One :class:`IKSolver` per robot, used from that robot's planning thread (it owns a ``pin.Data``).

The iteration is Levenberg–Marquardt-style DLS on the 6-D pose error in the base frame: the
damping is ``|e|² + ik.damping·min(1, 100·|e|)`` (large far from the target for robustness,
vanishing near it so convergence is quadratic, also near singularities). Joints are kept inside
their position limits: a step that would push a joint through a limit is recomputed with that
joint held at the limit (its Jacobian column removed), and the result is clamped. On a redundant
arm (FR3, 7 joints) the null-space motion pulls toward the seed, so consecutive waypoints stay on
one branch and the elbow does not drift. Revolute joints with more than one turn of range (UR5
±2π) return the 2π-equivalent nearest the seed.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv as _dposv

from wosplan.errors import BranchJumpError, OutOfWorkspaceError, UnreachableError, ValidationError
from wosplan.kinematics.model import RobotModel

__all__ = ["IKSolver"]

_TWO_PI = 2.0 * math.pi
_MAX_STEP = 0.5  # largest joint change per iteration [rad]
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_EYE6 = np.eye(6)
_INTERRUPT_EVERY = 128  # solve_path calls its interrupt hook once per this many poses (~15 ms)


def _dls_step(J: np.ndarray, e: np.ndarray, lam: float, dq0: np.ndarray | None) -> np.ndarray:
    """DLS step ``dq0 + J^T (J J^T + λI)^-1 (e − J dq0)``, scaled to at most _MAX_STEP rad.

    J J^T + λI is symmetric positive definite for λ > 0: a LAPACK Cholesky solve (``dposv``, ~1 µs
    against ~4 µs for ``np.linalg.solve``), with a least-squares fallback if it is numerically not.
    """
    A = J @ J.T
    A += lam * _EYE6
    r = e if dq0 is None else e - J @ dq0
    _, x, info = _dposv(A, r)
    if info != 0:
        x = np.linalg.lstsq(A, r, rcond=None)[0]
    dq = J.T @ x
    if dq0 is not None:
        dq += dq0
    m = float(np.abs(dq).max())
    if m > _MAX_STEP:
        dq *= _MAX_STEP / m
    return dq


class IKSolver:
    """Damped-least-squares IK of ``model``'s EE frame, with a pose cache.

    Settings come from ``model.config.ik`` (:class:`~wosplan.config.schema.IKConfig`):
    pos_tol: position tolerance [m]; rot_tol: rotation tolerance [rad]; max_iters: iterations per
    attempt; damping: DLS damping floor; max_branch_jump: largest joint change between consecutive
    waypoints [rad]; nullspace_gain: pull toward the seed per iteration (7-joint arms);
    cache_size: poses kept (LRU).

    Attributes:
        cache_hits / cache_misses: counters of :meth:`solve` calls answered from / not from the cache.
        interrupt: called every few poses of :meth:`solve_path`; what it raises ends it (None:
            never; the service's raises RequestCancelledError when a stop arrived).
    """

    def __init__(self, model: RobotModel) -> None:
        self.robot = model
        cfg = model.config
        self.settings = cfg.ik
        self.dof = model.dof
        self._model = model.model
        self._data = model.model.createData()  # own data: never shared with the RobotModel's
        self._fid = model.ee_frame_id
        self._q_min = np.asarray(cfg.limits.q_min, dtype=float)
        self._q_max = np.asarray(cfg.limits.q_max, dtype=float)
        self._home = np.clip(np.asarray(cfg.home, dtype=float), self._q_min, self._q_max)
        self._workspace = cfg.workspace
        self._names = model.joint_names
        revolute = np.array(
            [self._model.joints[i].shortname().startswith("JointModelR") for i in range(1, self.dof + 1)]
        )
        self._wrap = revolute & ((self._q_max - self._q_min) > _TWO_PI)
        self._wrap_idx = [int(j) for j in np.nonzero(self._wrap)[0]]
        self._q_min_l, self._q_max_l = self._q_min.tolist(), self._q_max.tolist()
        self._redundant = self.dof > 6
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self.cache_hits = 0
        self.cache_misses = 0
        self.interrupt: Callable[[], None] | None = None

    # -- public ---------------------------------------------------------------------------------
    def solve(self, R: np.ndarray, p: np.ndarray, seed: np.ndarray, *, index: int = 0) -> np.ndarray:
        """Joint positions [rad] (dof,) putting the EE frame at rotation ``R`` (3, 3), position ``p`` [m].

        Args:
            R, p: target pose in the robot's base frame.
            seed: start of the iteration (the previous waypoint's solution) [rad].
            index: the waypoint index, reported in errors.

        Raises:
            ValidationError: wrong shapes or non-finite numbers.
            OutOfWorkspaceError: ``p`` is outside the workspace box (details waypoint, position,
                lower, upper).
            UnreachableError: no solution within tolerance inside the joint limits (details waypoint,
                residual_pos [m], residual_rot [rad]).
        """
        R, p, seed = self._check_inputs(R, p, seed, index)
        q = self._cached(R, p, seed)
        return q.copy() if q is not None else self._solve_new(R, p, seed, index)

    def solve_path(self, targets: list[tuple[np.ndarray, np.ndarray]], seed: np.ndarray) -> np.ndarray:
        """Solve consecutive poses, each seeded with the previous solution (the first with ``seed``).

        Returns:
            (N, dof) joint waypoints [rad].

        Raises:
            BranchJumpError: a joint moves more than ``max_branch_jump`` [rad] between consecutive
                solutions (or from ``seed`` to the first); details waypoint, joint, joint_name,
                jump, threshold.
            What :attr:`interrupt` raises.
            UnreachableError, OutOfWorkspaceError, ValidationError: as :meth:`solve`.
        """
        prev = self._vector(seed, "seed", None)
        Rs, ps = self._check_path(targets, prev)
        out = np.empty((len(targets), self.dof))
        limit = self.settings.max_branch_jump
        interrupt = self.interrupt
        for i in range(len(targets)):
            if interrupt is not None and i and not i % _INTERRUPT_EVERY:
                interrupt()
            R, p = Rs[i], ps[i]
            q = self._cached(R, p, prev)  # within max_branch_jump of prev: no check needed
            if q is None:
                q = self._solve_new(R, p, prev, i)
                diff = np.abs(q - prev)
                j = int(np.argmax(diff))
                if diff[j] > limit:
                    frm = "the start configuration" if i == 0 else f"waypoint {i - 1}"
                    raise BranchJumpError(
                        f"waypoint {i}: IK solution jumps {diff[j]:.3f} rad on joint {self._names[j]} "
                        f"from {frm}, "
                        f"more than max_branch_jump {limit} rad (the pose needs another IK branch; add "
                        f"intermediate waypoints or move in joint space)",
                        waypoint=i,
                        joint=j,
                        joint_name=self._names[j],
                        jump=float(diff[j]),
                        threshold=limit,
                    )
            out[i] = q
            prev = out[i]
        return out

    def clear_cache(self) -> None:
        """Forget every cached pose."""
        self._cache.clear()

    # -- internals ------------------------------------------------------------------------------
    def _cached(self, R: np.ndarray, p: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
        """The cached solution of (R, p) when it is on seed's branch (within max_branch_jump), else
        None. R, p: contiguous float arrays (the key is their bytes)."""
        key = R.tobytes() + p.tobytes()
        q = self._cache.get(key)
        if q is None or float(np.abs(q - seed).max()) > self.settings.max_branch_jump:
            return None
        self._cache.move_to_end(key)
        self.cache_hits += 1
        return q

    def _solve_new(self, R: np.ndarray, p: np.ndarray, seed: np.ndarray, index: int) -> np.ndarray:
        self.cache_misses += 1
        self._check_target(R, p, index)
        q = self._solve_uncached(R, p, seed, index)
        if self.settings.cache_size > 0:
            key = R.tobytes() + p.tobytes()
            self._cache[key] = q.copy()
            self._cache.move_to_end(key)
            while len(self._cache) > self.settings.cache_size:
                self._cache.popitem(last=False)
        return q

    def _check_path(self, targets: list[tuple[np.ndarray, np.ndarray]], seed: np.ndarray):
        """All targets as (N, 3, 3) and (N, 3) float arrays, checked at once (the streaming hot
        path); on any problem the per-waypoint check names the culprit."""
        n = len(targets)
        try:
            Rs = np.array([t[0] for t in targets], dtype=float)
            ps = np.array([t[1] for t in targets], dtype=float)
        except (ValueError, TypeError, IndexError):
            Rs = ps = None
        shaped = Rs is not None and Rs.shape == (n, 3, 3) and ps.shape == (n, 3)
        if not (shaped and np.isfinite(Rs).all() and np.isfinite(ps).all()):
            for i, (R, p) in enumerate(targets):
                self._check_inputs(R, p, seed, i)
            raise ValidationError("targets must be (rotation (3, 3), position (3,)) pairs", field="pose")
        return Rs, ps

    def _vector(self, x: np.ndarray, name: str, index: int | None) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.shape != (self.dof,) or not np.isfinite(arr).all():
            raise ValidationError(
                f"{name} must be {self.dof} finite joint positions [rad], got {np.asarray(x).tolist()}",
                field=name,
                waypoint=index,
            )
        return arr

    def _check_inputs(
        self, R: np.ndarray, p: np.ndarray, seed: np.ndarray, index: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R = np.ascontiguousarray(R, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        if R.shape != (3, 3) or p.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(p).all()):
            raise ValidationError(
                f"waypoint {index}: the target must be a finite rotation (3, 3) and position (3,), "
                f"got shapes {R.shape} and {p.shape}",
                field="pose",
                waypoint=index,
            )
        return R, p, self._vector(seed, "seed", index)

    def _check_target(self, R: np.ndarray, p: np.ndarray, index: int) -> None:
        """A proper rotation, and a position inside the workspace box (cache misses only; in Python
        floats, as :meth:`Workspace.contains`: a few numpy calls would cost more than the arithmetic)."""
        (a, b, c), (d, e, f), (g, h, i) = R.tolist()
        det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        # R^T R - I, entry by entry (the columns' norms and dot products)
        off = (a * a + d * d + g * g - 1.0, b * b + e * e + h * h - 1.0, c * c + f * f + i * i - 1.0,
               a * b + d * e + g * h, a * c + d * f + g * i, b * c + e * f + h * i)  # fmt: skip
        if max(map(abs, off)) > 1e-6 or det < 0:
            raise ValidationError(
                f"waypoint {index}: the target rotation is not orthonormal with det +1",
                field="pose",
                waypoint=index,
            )
        ws = self._workspace
        if not ws.contains(p):
            axis = int(np.argmax(np.maximum(ws.lower - p, p - ws.upper)))
            raise OutOfWorkspaceError(
                f"waypoint {index}: position {p.tolist()} m is outside the workspace box of "
                f"{self.robot.config.id}: {'xyz'[axis]} = {p[axis]:.4f} m is not within "
                f"[{ws.lower[axis]}, {ws.upper[axis]}] (base frame)",
                waypoint=index,
                position=p,
                lower=ws.lower,
                upper=ws.upper,
                axis="xyz"[axis],
            )

    def _solve_uncached(self, R: np.ndarray, p: np.ndarray, seed: np.ndarray, index: int) -> np.ndarray:
        q, err_p, err_r = self._iterate(R, p, seed)
        if q is None and np.max(np.abs(self._home - seed)) > 1e-9:
            q_home, hp, hr = self._iterate(R, p, self._home)  # one restart, from home
            if q_home is not None:
                q = q_home
            elif hp + hr < err_p + err_r:
                err_p, err_r = hp, hr
        if q is None:
            raise UnreachableError(
                f"waypoint {index}: no joint configuration within the limits of {self.robot.config.id} "
                f"reaches the pose: best residual {err_p:.3g} m, {err_r:.3g} rad (tolerance "
                f"{self.settings.pos_tol:g} m, {self.settings.rot_tol:g} rad)",
                waypoint=index,
                residual=math.hypot(err_p, err_r),
                residual_pos=err_p,
                residual_rot=err_r,
            )
        return self._nearest_turn(q, seed)

    def _iterate(
        self, R_t: np.ndarray, p_t: np.ndarray, seed: np.ndarray
    ) -> tuple[np.ndarray | None, float, float]:
        """DLS from ``seed``: (solution or None, position residual [m], rotation residual [rad]).

        The loop runs ~2-3 times per streamed pose, and numpy's per-call overhead (~1 µs) is most
        of its cost (pinocchio's kinematics take < 1 µs): it keeps the calls few.
        """
        model, data, fid = self._model, self._data, self._fid
        s = self.settings
        pos_tol, rot_tol, damping = s.pos_tol, s.rot_tol, s.damping
        q_min, q_max = self._q_min, self._q_max
        q = np.minimum(np.maximum(seed, q_min), q_max)
        q_ref = q
        e = np.empty(6)
        k_null = s.nullspace_gain if self._redundant else 0.0
        best_p = best_r = math.inf
        for _ in range(s.max_iters):
            # joint Jacobians and placements in one pass (the frame Jacobian is then a lookup)
            pin.computeJointJacobians(model, data, q)
            oMf = pin.updateFramePlacement(model, data, fid)
            e[:3] = p_t - oMf.translation
            e[3:] = pin.log3(R_t @ oMf.rotation.T)
            e0, e1, e2_, e3, e4, e5 = e.tolist()
            ep = math.sqrt(e0 * e0 + e1 * e1 + e2_ * e2_)
            er = math.sqrt(e3 * e3 + e4 * e4 + e5 * e5)
            if ep + er < best_p + best_r:
                best_p, best_r = ep, er
            if ep <= pos_tol and er <= rot_tol:
                return q, ep, er
            J = pin.getFrameJacobian(model, data, fid, _LWA)
            # Damping: |e|² far from the target; the floor fades below 1 cm/10 mrad of error so that
            # near-singular (but reachable) poses still converge to 1e-6 m.
            lam = ep * ep + er * er + damping * min(1.0, 100.0 * (ep + er))
            # Null-space pull only while far: near the target, pure Gauss-Newton steps converge fast.
            dq0 = k_null * (q_ref - q) if k_null and ep + er > 1e-3 else None
            dq = _dls_step(J, e, lam, dq0)
            q_new = q + dq
            q_clip = np.minimum(np.maximum(q_new, q_min), q_max)
            # q is within the limits, so a clipped joint is one the step pushed through a limit
            blocked = q_clip != q_new
            if blocked.any():
                # Hold the joints that would cross a limit there, and redistribute the motion.
                dq_lim = q_clip - q
                Jf = J.copy()
                Jf[:, blocked] = 0.0
                e_rest = e - J[:, blocked] @ dq_lim[blocked]
                dq = _dls_step(Jf, e_rest, lam, None if dq0 is None else np.where(blocked, 0.0, dq0))
                dq[blocked] = dq_lim[blocked]
                q_clip = np.minimum(np.maximum(q + dq, q_min), q_max)
            q = q_clip
        return None, best_p, best_r

    def _nearest_turn(self, q: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """Shift multi-turn revolute joints by whole turns toward ``seed``, staying within limits."""
        if not self._wrap_idx:
            return q
        q = q.copy()
        for j in self._wrap_idx:
            lo, hi, qj = self._q_min_l[j], self._q_max_l[j], float(q[j])
            # the whole-turn shift nearest the seed, then a turn back inside if that left the range
            # (a tie of two equally near turns goes to the lower one, as a search from below would)
            c = qj + _TWO_PI * math.ceil((float(seed[j]) - qj) / _TWO_PI - 0.5)
            if c > hi:
                c -= _TWO_PI * math.ceil((c - hi) / _TWO_PI)
            elif c < lo:
                c += _TWO_PI * math.ceil((lo - c) / _TWO_PI)
            if lo <= c <= hi:
                q[j] = c
        return q
