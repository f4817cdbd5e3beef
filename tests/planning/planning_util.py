"""Helpers shared by the planning tests (a uniquely named module: ``conftest`` is not importable
from several test folders at once)."""

from __future__ import annotations

import numpy as np

from wosplan.planning.limits import JointLimits

FC = 100.0  # control rate of every planner here [Hz]


def make_limits(
    dof: int = 6,
    *,
    q: float = 3.0,
    v: float = 2.0,
    a: float = 10.0,
    j: float | None = None,
) -> JointLimits:
    """Symmetric limits, the same on every joint: |q| <= q, |qd| <= v, |qdd| <= a (|jerk| <= j)."""
    return JointLimits(
        np.full(dof, -q),
        np.full(dof, q),
        np.full(dof, v),
        np.full(dof, a),
        None if j is None else np.full(dof, j),
        names=tuple(f"j{i + 1}" for i in range(dof)),
    )
