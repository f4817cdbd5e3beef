"""Per-joint kinematic limits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wosplan.errors import ValidationError

__all__ = ["JointLimits", "out_of_reach"]

#: Relative margin of :func:`out_of_reach` (it must never refuse what the planner would plan).
REACH_RTOL = 1e-6


@dataclass(frozen=True)
class JointLimits:
    """Limits of one arm, one entry per joint.

    q_min, q_max: position range [rad]. v_max: |velocity| bound [rad/s].
    a_max: |acceleration| bound [rad/s²]. j_max: |jerk| bound [rad/s³], or ``None`` for no jerk limit.
    names: joint names, used in error messages.
    """

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray | None = None
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        arrays = {"q_min": self.q_min, "q_max": self.q_max, "v_max": self.v_max, "a_max": self.a_max}
        if self.j_max is not None:
            arrays["j_max"] = self.j_max
        dof = None
        for name, value in arrays.items():
            arr = np.asarray(value, dtype=float)
            if arr.ndim != 1 or arr.size == 0:
                raise ValidationError(f"limits.{name} must be a non-empty 1-D list", field=name)
            if dof is None:
                dof = arr.size
            elif arr.size != dof:
                raise ValidationError(
                    f"limits.{name} has {arr.size} entries, expected {dof} (one per joint)", field=name
                )
            if not np.all(np.isfinite(arr)):
                raise ValidationError(f"limits.{name} must be finite, got {arr.tolist()}", field=name)
            object.__setattr__(self, name, arr)
        for name in ("v_max", "a_max", "j_max"):
            arr = arrays.get(name)
            if arr is not None and np.any(np.asarray(arr) <= 0):
                j = int(np.argmin(arr))
                raise ValidationError(
                    f"limits.{name}[{j}] = {float(arr[j])} must be > 0", field=name, joint=j
                )
        bad = np.nonzero(self.q_min >= self.q_max)[0]
        if bad.size:
            j = int(bad[0])
            raise ValidationError(
                f"limits: joint {j} has q_min {self.q_min[j]} >= q_max {self.q_max[j]}",
                field="q_min",
                joint=j,
            )
        if self.names is not None and len(self.names) != dof:
            raise ValidationError(
                f"limits.names has {len(self.names)} entries, expected {dof}", field="names"
            )

    @property
    def dof(self) -> int:
        return int(self.q_min.size)

    def joint_name(self, j: int) -> str:
        return self.names[j] if self.names else f"joint {j}"

    def widened(self, qd0: np.ndarray, qdd0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v, a)``: v_max and a_max widened to an initial velocity and acceleration beyond them,
        as the planner's bounds are (a robot that starts marginally out of a limit can be brought
        back); the reach and breach tests widen the same way, so they never refuse what it plans."""
        return np.maximum(self.v_max, np.abs(qd0)), np.maximum(self.a_max, np.abs(qdd0))


def out_of_reach(limits: JointLimits, init: np.ndarray, W: np.ndarray, D: np.ndarray) -> bool:
    """Whether no trajectory that keeps the velocity and acceleration limits at all times (widened
    to the initial state, as the planner's bounds are) passes every waypoint but the last on time,
    whatever the last segment's duration (which the ``tail`` policy lengthens).

    init: (3, dof) q, qd, qdd at the start; W: (N, dof) waypoints; D: (N,) durations [s]. True
    when a waypoint is further from the previous one than v_max covers in its duration, or the
    first is further from where the start's velocity leads than a_max D^2 / 2 can bend it: a
    necessary condition (False proves nothing), for a plan kept within limits between ticks too.
    A stream that fell behind its buffer fails it for its oldest waypoints, so they can be dropped
    without a trial.
    """
    n = W.shape[0] - 1  # the last segment is left out
    if n < 1:
        return False
    q0, qd0, qdd0 = init[0], init[1], init[2]
    slack = 1.0 + REACH_RTOL
    v, a = limits.widened(qd0, qdd0)
    v, a = v * slack, a * slack
    step = np.abs(np.diff(W[: n + 1], axis=0, prepend=q0[None, :])[:n])
    if (step > v * D[:n, None]).any():
        return True
    return bool((np.abs(W[0] - q0 - qd0 * D[0]) > 0.5 * a * D[0] ** 2).any())
