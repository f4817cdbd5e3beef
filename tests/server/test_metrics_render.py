"""The /metrics exposition text: label escaping, histogram buckets, label-less samples."""

from __future__ import annotations

import math

from wosplan.server.metrics import ServerCounters, render


def _hist(counts: list[int]) -> dict:
    return {"buckets": [0.001, 0.01, math.inf], "counts": counts, "sum": 0.25, "count": counts[-1]}


def _robot(ticks: int) -> dict:
    return {
        "requests": {"rt-move-cartesian": 3},
        "errors": {"infeasible": 1},
        "ik_time": _hist([1, 2, 3]),
        "plan_time": _hist([0, 2, 3]),
        "dispatcher": {"lateness": _hist([5, 9, 9]), "ticks": ticks, "missed_ticks": 0, "control_hz": 100,
                       "fault": None},
    }  # fmt: skip


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if not line.startswith("#")]


def test_histograms_have_one_bucket_line_per_bound_with_the_robot_label() -> None:
    text = render([("fr3", _robot(7)), ("lite6", _robot(8))], ServerCounters())
    lines = _lines(text)
    assert 'wosplan_ik_seconds_bucket{robot="fr3",le="0.001"} 1' in lines
    assert 'wosplan_ik_seconds_bucket{robot="fr3",le="+Inf"} 3' in lines
    assert 'wosplan_tick_lateness_seconds_bucket{robot="lite6",le="0.01"} 9' in lines
    assert 'wosplan_plan_seconds_sum{robot="lite6"} 0.25' in lines
    assert 'wosplan_plan_seconds_count{robot="fr3"} 3' in lines
    assert 'wosplan_dispatcher_ticks_total{robot="lite6"} 8' in lines
    assert sum(1 for line in lines if line.startswith("wosplan_ik_seconds_bucket")) == 6
    assert text.count("# TYPE wosplan_ik_seconds histogram") == 1  # declared once for both robots


def test_label_values_are_escaped_and_samples_without_labels_have_no_braces() -> None:
    counters = ServerCounters()
    counters.count('we"ird\\id\nx', "get-state", "http", "unknown_robot")
    counters.ws_connections = 2
    lines = _lines(render([], counters))
    want = 'robot="we\\"ird\\\\id\\nx",type="get-state",transport="http",outcome="unknown_robot"'
    assert f"wosplan_requests_total{{{want}}} 1" in lines
    assert "wosplan_ws_connections 2" in lines
    # rendered twice (cached label text): the same answer
    assert _lines(render([], counters)) == lines


def test_equal_keys_of_other_types_keep_their_own_text() -> None:
    counters = ServerCounters()
    for robot in (1, 1.0, True):  # one dict key, three label values
        counters.count(robot, "stop", "ws", "ok")  # type: ignore[arg-type]
    text = render([], counters)
    assert 'robot="1",' in text and 'robot="1.0",' not in text  # counted under one key, as before
    counters = ServerCounters()
    counters.count(True, "stop", "ws", "ok")  # type: ignore[arg-type]
    assert 'robot="True",' in render([], counters)


def test_driver_families_shared_counters_are_counters_by_family_and_unknown_keys_stay_out() -> None:
    groups = {"pybullet": {"physics_steps": 12000, "physics_missed_steps": 37, "secret": 5}, "libfranka": {}}
    text = render([], ServerCounters(), groups=groups)
    lines = _lines(text)
    assert 'wosplan_physics_steps_total{family="pybullet"} 12000' in lines
    assert 'wosplan_physics_missed_steps_total{family="pybullet"} 37' in lines
    assert "# TYPE wosplan_physics_missed_steps_total counter" in text
    assert "secret" not in text and "libfranka" not in text
    assert "wosplan_physics_steps_total" not in render([], ServerCounters())  # no family: not declared


def test_http_connections_closed_for_a_late_request_are_one_counter() -> None:
    text = render([], ServerCounters(), http_timed_out=3)
    assert "wosplan_http_connections_timed_out_total 3" in _lines(text)
    assert "# TYPE wosplan_http_connections_timed_out_total counter" in text
