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
    (e.UnauthorizedError, 401), (e.DriverError, 409), (e.LockstepFailedError, 500),
    (e.LockstepTimeoutError, 503), (e.TooManyConnectionsError, 503), (e.RequestCancelledError, 409),
]


@pytest.mark.parametrize(("cls", "status"), STATUS, ids=lambda v: getattr(v, "__name__", str(v)))
def test_each_error_answers_with_its_status(cls, status) -> None:
    assert http_status(cls("x")) == status


def test_a_subclass_answers_with_its_nearest_listed_base() -> None:
    class Special(e.SolverError):
        pass

    assert http_status(Special("x")) == 500 and http_status(e.ServeRefusedError("x")) == 500


def test_a_failed_lockstep_loop_answers_sim_advance_with_its_code(monkeypatch) -> None:
    from server_util import running_server

    def tick(*_a: object) -> bool:
        raise ValueError("boom")

    with running_server() as s:
        monkeypatch.setattr(s.cell.runtime.dispatchers["fr3"], "tick", tick)  # the loop's next tick fails
        for _ in range(2):  # and stays failed
            r = s.post("/v1/sim/advance", {"seconds": 0.01})
            assert r.status_code == 500 and r.json()["error"]["code"] == "lockstep_failed", r.text
            assert "boom" in r.json()["error"]["details"]["error"]
        assert s.post("/v1/sim/pause").json()["error"]["code"] == "lockstep_failed"
        assert s.get("/v1/robots").status_code == 200  # the rest of the daemon still answers
