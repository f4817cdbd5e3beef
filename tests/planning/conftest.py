"""Fixtures of the planning tests: a few limit sets and planners built on them."""

from __future__ import annotations

import numpy as np
import pytest
from planning_util import FC, make_limits

from wosplan.planning.limits import JointLimits
from wosplan.planning.planner import Planner


@pytest.fixture
def limits6() -> JointLimits:
    return make_limits(6)


@pytest.fixture
def planner6(limits6: JointLimits) -> Planner:
    return Planner(limits6, degree=5, control_hz=FC)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240603)
