"""Fixtures of the planning tests: a few limit sets and planners built on them."""

from __future__ import annotations

import numpy as np
import pytest

from wosplan.planning.limits import JointLimits
from wosplan.planning.planner import Planner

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


@pytest.fixture
def limits6() -> JointLimits:
    return make_limits(6)


@pytest.fixture
def planner6(limits6: JointLimits) -> Planner:
    return Planner(limits6, degree=5, control_hz=FC)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240603)
