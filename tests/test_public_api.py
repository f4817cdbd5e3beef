"""The package's public surface is pinned: adding or removing a name is a deliberate change."""

import subprocess
import sys

import wosplan

EXPECTED = {
    "__version__",
    "BranchJumpError", "CellConfig", "CellService", "ConfigError", "DriverError", "IKSolver",
    "InfeasibleError", "JointLimits", "KinematicsError", "NoGripperError", "OutOfWorkspaceError",
    "PayloadTooLargeError", "Planner", "PlanningError", "RobotConfig", "RobotFaultError", "RobotModel",
    "RobotService", "Solution", "SolverError", "Trajectory", "UnauthorizedError", "UnknownRobotError",
    "UnreachableError", "ValidationError", "WosplanError", "load_cell", "load_robot", "parse_pose",
}


def test_exported_names_are_pinned():
    assert set(wosplan.__all__) == EXPECTED


def test_every_exported_name_resolves():
    for name in wosplan.__all__:
        assert getattr(wosplan, name) is not None, name


def test_unknown_attribute_raises():
    try:
        wosplan.not_a_name  # noqa: B018
    except AttributeError as exc:
        assert "not_a_name" in str(exc)
    else:
        raise AssertionError("expected AttributeError")


def test_every_error_derives_from_the_root_and_has_a_code():
    for name in wosplan.__all__:
        obj = getattr(wosplan, name)
        if isinstance(obj, type) and issubclass(obj, Exception):
            assert issubclass(obj, wosplan.WosplanError), name
            assert obj is wosplan.WosplanError or obj.code not in ("", "internal"), name


def test_import_is_lazy():
    """`import wosplan` must not pull Pinocchio, pybullet or OSQP (keeps the CLI's --help fast)."""
    code = (
        "import sys, wosplan; "
        "print(','.join(m for m in ('pinocchio', 'pybullet', 'osqp') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_one_error_tree():
    """Every error class wosplan defines, the server's included, derives from WosplanError; none
    carries an HTTP status (the server maps codes to statuses)."""
    from wosplan import errors
    from wosplan.server import app, run

    classes = [getattr(errors, n) for n in errors.__all__]
    classes += [app.ClockModeError, app.UnknownMotionError, run.ServeRefusedError]
    for cls in classes:
        assert issubclass(cls, wosplan.WosplanError), cls
        assert not hasattr(cls, "http_status"), cls
