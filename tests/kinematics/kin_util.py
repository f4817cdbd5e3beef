"""Helpers shared by the kinematics tests (a uniquely named module, not ``conftest``)."""

from __future__ import annotations

import numpy as np

from wosplan.kinematics import RobotModel


def random_reachable(model: RobotModel, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random in-limit configurations whose EE position lies inside the workspace box."""
    lim = model.config.limits
    out = []
    while len(out) < n:
        q = rng.uniform(lim.q_min, lim.q_max)
        if model.config.workspace.contains(model.fk_position(q)):
            out.append(q)
    return np.array(out)
