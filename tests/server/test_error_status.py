"""The HTTP status of every error class lives in the server (wosplan.server.errors.HTTP_STATUS)."""

from __future__ import annotations

import pytest

from wosplan import errors as e
from wosplan.server.errors import http_status

STATUS = [
    (e.WosplanError, 500), (e.ValidationError, 422), (e.ConfigError, 422), (e.ClockModeError, 409),
    (e.PayloadTooLargeError, 413), (e.UnknownRobotError, 404), (e.UnknownMotionError, 404),
    (e.KinematicsError, 422), (e.UnreachableError, 422), (e.BranchJumpError, 422),
    (e.OutOfWorkspaceError, 422), (e.PlanningError, 422), (e.InfeasibleError, 422),
    (e.SolverError, 500), (e.RobotFaultError, 409), (e.NoGripperError, 409),
    (e.UnauthorizedError, 401), (e.DriverError, 409),
]


@pytest.mark.parametrize(("cls", "status"), STATUS, ids=lambda v: getattr(v, "__name__", str(v)))
def test_each_error_answers_with_its_status(cls, status) -> None:
    assert http_status(cls("x")) == status


def test_a_subclass_answers_with_its_nearest_listed_base() -> None:
    class Special(e.SolverError):
        pass

    assert http_status(Special("x")) == 500 and http_status(e.ServeRefusedError("x")) == 500
