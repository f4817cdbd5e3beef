"""The wire form of the service's answers: the server turns the service's dataclasses into the
contract's JSON objects here (docs/api.md), so the service knows no wire format."""

from __future__ import annotations

from typing import Any

from wosplan.service.robot import MotionRecord, MoveResult

__all__ = ["motion_answer", "move_answer"]


def move_answer(result: MoveResult) -> dict[str, Any]:
    """A move's (or stop's) answer: ``motion_id``, ``start_time``, ``duration``,
    ``joint_waypoints``, ``timing``, and the extensions ``plan`` and ``result.extra``."""
    sol = result.solution
    out = {
        "motion_id": result.motion_id,
        "start_time": result.start_time,
        "duration": result.duration,
        "joint_waypoints": result.joint_waypoints,
        "timing": {"ik_ms": result.ik_ms, "plan_ms": result.plan_ms, "plan_cpu_ms": result.plan_cpu_ms},
        # extensions of the v1 contract (documented in docs/api.md)
        "plan": {
            "path": sol.path,
            "on_infeasible": sol.policy,
            "applied": sol.applied,
            "scale": sol.scale,
            "tail_extension": sol.tail_extension,
            "durations": [float(d) for d in sol.durations],
        },
    }
    out.update(result.extra)
    return out


def motion_answer(rec: MotionRecord) -> dict[str, Any]:
    """``GET .../motions/{id}``: ``id``, ``status``, ``start_time``, ``duration``,
    ``max_tracking_error`` and, when aborted, ``reason``."""
    out: dict[str, Any] = {
        "id": rec.id,
        "status": rec.status,
        "start_time": rec.start_time,
        "duration": rec.duration,
        "max_tracking_error": rec.max_tracking_error,
    }
    if rec.reason:
        out["reason"] = rec.reason
    return out
