"""``/metrics`` in the Prometheus text exposition format (version 0.0.4).

Per robot, from :meth:`RobotService.metrics`: IK and planning time histograms, dispatcher tick
lateness histogram, ticks, missed ticks, late offers, fault; service requests and errors by type /
code. From the server (:class:`ServerCounters`): requests by robot, type, transport and outcome
(including those refused at the edge, which never reach the service), WebSocket connections and
the state frames coalesced / motion events dropped for slow clients.
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["CONTENT_TYPE", "ServerCounters", "render"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class ServerCounters:
    """Counters owned by the event loop (only touched from it, so no locks)."""

    def __init__(self) -> None:
        self.requests: Counter[tuple[str, str, str, str]] = Counter()
        self.ws_connections = 0
        self.ws_connections_total = 0
        self.ws_state_coalesced = 0
        self.ws_motion_dropped = 0

    def count(self, robot: str | None, kind: str, transport: str, outcome: str) -> None:
        """One request: robot id (``""`` for none), type, ``http``/``ws``, ``ok`` or an error code."""
        self.requests[(robot or "", kind, transport, outcome)] += 1


def _esc(value: Any) -> str:
    return str(value).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _key(labels: Mapping[str, Any]) -> tuple[tuple[str, str], ...]:
    # the values as text: 1, 1.0 and True are one dict key but three label values
    return tuple((k, str(v)) for k, v in labels.items())


@functools.lru_cache(maxsize=4096)
def _label_body(items: tuple[tuple[str, str], ...]) -> str:
    """``k="v",...`` of the labels, escaped (the same few label sets recur in every render)."""
    return ",".join(f'{k}="{_esc(v)}"' for k, v in items)


@functools.lru_cache(maxsize=1024)
def _le(bound: float) -> str:
    return "+Inf" if math.isinf(bound) else repr(float(bound))


def _num(v: float) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "NaN"
        if math.isinf(v):
            return "+Inf" if v > 0 else "-Inf"
        return repr(v)
    return str(v)


class _Writer:
    """The exposition lines. A page polls ``/metrics`` every 2 s on the event loop that serves the
    robots' requests, so each line is one format of cached label text (a render of the default
    cell took ~1 ms when every sample escaped its labels)."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self._declared: set[str] = set()

    def declare(self, name: str, kind: str, help_text: str) -> None:
        if name not in self._declared:
            self._declared.add(name)
            self.lines.append(f"# HELP {name} {help_text}")
            self.lines.append(f"# TYPE {name} {kind}")

    def sample(self, name: str, labels: Mapping[str, Any], value: float) -> None:
        body = _label_body(_key(labels)) if labels else ""
        self.lines.append(f"{name}{{{body}}} {_num(value)}" if body else f"{name} {_num(value)}")

    def histogram(self, name: str, labels: Mapping[str, Any], snap: Mapping[str, Any]) -> None:
        body = _label_body(_key(labels))
        head = f"{name}_bucket{{{body}," if body else f"{name}_bucket{{"
        self.lines.extend(
            f'{head}le="{_le(bound)}"}} {_num(count)}'
            for bound, count in zip(snap["buckets"], snap["counts"], strict=True)
        )
        self.sample(f"{name}_sum", labels, float(snap["sum"]))
        self.sample(f"{name}_count", labels, snap["count"])


#: A driver family's shared counters that ``/metrics`` shows: (key, metric name, help).
_GROUP_COUNTERS = (
    ("physics_steps", "wosplan_physics_steps_total", "Steps the family's physics simulator took."),
    ("physics_missed_steps", "wosplan_physics_missed_steps_total",
     "Real-time physics steps the simulator dropped, too far behind the clock (its arms stood still)."),
)  # fmt: skip


def render(
    robots: Iterable[tuple[str, Mapping[str, Any]]],
    counters: ServerCounters,
    gc_pauses: Mapping[str, Any] | None = None,
    log_records_dropped: int = 0,
    groups: Mapping[str, Mapping[str, float]] | None = None,
    http_timed_out: int = 0,
) -> str:
    """The exposition text for ``(robot_id, svc.metrics())`` pairs, the server counters, the
    collector's pauses (:meth:`~wosplan.runtime.heap.GcPauses.snapshot`), the log records
    dropped (:func:`~wosplan.server.logs.dropped_records`), the driver families' shared
    counters (:meth:`~wosplan.service.cell.CellService.group_metrics`) and the HTTP connections
    closed for a request that did not arrive in time
    (:func:`~wosplan.server.timeouts.timed_out_connections`)."""
    w = _Writer()
    robots = list(robots)
    hists = (
        ("ik_time", "wosplan_ik_seconds", "Inverse-kinematics time per Cartesian request [s]."),
        ("plan_time", "wosplan_plan_seconds", "Trajectory planning time per request [s]."),
    )
    for key, name, text in hists:
        w.declare(name, "histogram", text)
        for rid, m in robots:
            w.histogram(name, {"robot": rid}, m[key])
    w.declare(
        "wosplan_tick_lateness_seconds", "histogram", "Dispatcher tick lateness behind its deadline [s]."
    )
    for rid, m in robots:
        w.histogram("wosplan_tick_lateness_seconds", {"robot": rid}, m["dispatcher"]["lateness"])
    scalars = (
        (
            "wosplan_dispatcher_ticks_total",
            "counter",
            "Dispatcher ticks run.",
            lambda m: m["dispatcher"]["ticks"],
        ),
        (
            "wosplan_missed_ticks_total",
            "counter",
            "Dispatcher ticks missed (deadline passed).",
            lambda m: m["dispatcher"]["missed_ticks"],
        ),
        (
            "wosplan_late_offers_total",
            "counter",
            "Plans that missed their reserved switch tick and were re-planned.",
            lambda m: m.get("late_offers", 0),
        ),
        (
            "wosplan_robot_faulted",
            "gauge",
            "1 while the robot is faulted.",
            lambda m: 0 if m["dispatcher"].get("fault") is None else 1,
        ),
        (
            "wosplan_control_hz",
            "gauge",
            "Dispatcher rate [Hz].",
            lambda m: float(m["dispatcher"]["control_hz"]),
        ),
        (
            "wosplan_dispatcher_rt_priority",
            "gauge",
            "SCHED_FIFO priority the dispatcher thread runs with (0: normal scheduling).",
            lambda m: m["dispatcher"].get("rt_priority", 0),
        ),
    )
    scalars += (
        ("wosplan_ik_cache_hits_total", "counter", "IK poses answered from the pose cache.",
         lambda m: m.get("ik_cache_hits", 0)),
        ("wosplan_ik_cache_misses_total", "counter", "IK poses solved (not in the pose cache).",
         lambda m: m.get("ik_cache_misses", 0)),
        ("wosplan_plan_cache_hits_total", "counter", "Planner QP-structure lookups answered from its cache.",
         lambda m: m.get("plan_cache_hits", 0)),
        ("wosplan_plan_cache_misses_total", "counter", "Planner QP structures built (cache misses).",
         lambda m: m.get("plan_cache_misses", 0)),
        ("wosplan_plan_cache_warmed_total", "counter",
         "Planner QP structures built ahead of use between a stream's requests (not lookups).",
         lambda m: m.get("plan_cache_warmed", 0)),
        ("wosplan_stream_continued_total", "counter",
         "Duration-form requests that continued the previous request's schedule.",
         lambda m: m.get("stream_continued", 0)),
    )  # fmt: skip
    for name, kind, text, get in scalars:
        w.declare(name, kind, text)
        for rid, m in robots:
            w.sample(name, {"robot": rid}, get(m))
    # drivers with a control loop of their own (libfranka: 1 kHz), counted by the driver itself
    drivers = [(rid, m["dispatcher"].get("driver", {})) for rid, m in robots]
    looped = [(rid, d) for rid, d in drivers if "cycles" in d]
    for key, name, kind, text in (
        ("cycles", "wosplan_driver_cycles_total", "counter", "Cycles of the driver's own control loop."),
        ("missed_cycles", "wosplan_driver_missed_cycles_total", "counter",
         "Control-loop cycles the driver missed (the robot bridged them)."),
        ("control_command_success_rate", "wosplan_driver_command_success_rate", "gauge",
         "The robot's share of commands received in its last 100 cycles (libfranka)."),
    ):
        if looped:
            w.declare(name, kind, text)
        for rid, d in looped:
            w.sample(name, {"robot": rid}, float(d[key]))
    for key, name, text in _GROUP_COUNTERS:
        shown = [(fam, m[key]) for fam, m in sorted((groups or {}).items()) if key in m]
        if shown:
            w.declare(name, "counter", text)
        for fam, value in shown:
            w.sample(name, {"family": fam}, value)
    w.declare(
        "wosplan_service_requests_total", "counter", "Requests that reached the motion service, by type."
    )
    for rid, m in robots:
        for kind, n in sorted(m["requests"].items()):
            w.sample("wosplan_service_requests_total", {"robot": rid, "type": kind}, n)
    w.declare("wosplan_service_errors_total", "counter", "Motion-service errors, by error code.")
    for rid, m in robots:
        for code, n in sorted(m["errors"].items()):
            w.sample("wosplan_service_errors_total", {"robot": rid, "code": code}, n)
    w.declare(
        "wosplan_requests_total",
        "counter",
        "Requests answered by the server, by robot, type, transport and outcome (ok or error code).",
    )
    for (rid, kind, transport, outcome), n in sorted(counters.requests.items()):
        w.sample(
            "wosplan_requests_total",
            {"robot": rid, "type": kind, "transport": transport, "outcome": outcome},
            n,
        )
    w.declare("wosplan_errors_total", "counter", "Error answers, by robot and error code.")
    errors: Counter[tuple[str, str]] = Counter()
    for (rid, _kind, _t, outcome), n in counters.requests.items():
        if outcome != "ok":
            errors[(rid, outcome)] += n
    for (rid, code), n in sorted(errors.items()):
        w.sample("wosplan_errors_total", {"robot": rid, "code": code}, n)
    w.declare("wosplan_ws_connections", "gauge", "Open WebSocket connections.")
    w.sample("wosplan_ws_connections", {}, counters.ws_connections)
    w.declare("wosplan_ws_connections_total", "counter", "WebSocket connections accepted.")
    w.sample("wosplan_ws_connections_total", {}, counters.ws_connections_total)
    w.declare(
        "wosplan_ws_state_frames_coalesced_total",
        "counter",
        "State frames replaced by a newer one before a slow client took them.",
    )
    w.sample("wosplan_ws_state_frames_coalesced_total", {}, counters.ws_state_coalesced)
    w.declare(
        "wosplan_ws_motion_events_dropped_total",
        "counter",
        "Motion events dropped (oldest first) for clients whose queue was full.",
    )
    w.sample("wosplan_ws_motion_events_dropped_total", {}, counters.ws_motion_dropped)
    w.declare(
        "wosplan_http_connections_timed_out_total",
        "counter",
        "HTTP connections closed because a whole request did not arrive within the request timeout.",
    )
    w.sample("wosplan_http_connections_timed_out_total", {}, http_timed_out)
    if gc_pauses is not None:
        w.declare(
            "wosplan_gc_pause_seconds",
            "histogram",
            "Garbage-collector pauses, by generation: every Python thread waits them out [s].",
        )
        for gen, snap in sorted(gc_pauses["pauses"].items()):
            w.histogram("wosplan_gc_pause_seconds", {"generation": gen}, snap)
        w.declare("wosplan_gc_frozen_objects", "gauge", "Objects in the collector's permanent generation.")
        w.sample("wosplan_gc_frozen_objects", {}, gc_pauses["frozen"])
    w.declare(
        "wosplan_log_records_dropped_total",
        "counter",
        "Log records dropped because the log's queue was full (stderr not drained).",
    )
    w.sample("wosplan_log_records_dropped_total", {}, log_records_dropped)
    return "\n".join(w.lines) + "\n"
