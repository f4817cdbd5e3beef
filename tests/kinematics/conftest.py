"""Fixtures for the kinematics tests: the default cell's robots, their models and IK solvers."""

from __future__ import annotations

import pytest

from wosplan.config import RobotConfig, load_cell
from wosplan.kinematics import RobotModel
from wosplan.kinematics.ik import IKSolver

ROBOT_IDS = ("fr3", "lite6", "ur5")


@pytest.fixture(scope="session")
def robot_configs() -> dict[str, RobotConfig]:
    return {r.id: r for r in load_cell().robots}


@pytest.fixture(scope="session")
def models(robot_configs: dict[str, RobotConfig]) -> dict[str, RobotModel]:
    return {rid: RobotModel(cfg) for rid, cfg in robot_configs.items()}


@pytest.fixture(params=ROBOT_IDS)
def model(request: pytest.FixtureRequest, models: dict[str, RobotModel]) -> RobotModel:
    return models[request.param]


@pytest.fixture
def solver(model: RobotModel) -> IKSolver:
    return IKSolver(model)
