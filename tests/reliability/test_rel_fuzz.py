"""Property-based fuzzing against a real daemon (lockstep clock): schemathesis on every operation of
the daemon's own OpenAPI document, and hypothesis-generated waypoint lists (NaN, ±inf, huge and
tiny numbers, random lengths and durations). Never a 5xx, never an unexpected ERROR log record,
every rejection in the contract's error shape, and the dispatched stream within the limits.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from rel_util import assert_within_limits
from server_util import MAX_WAYPOINTS, Served, running_server
from support.api_doc import documented_error_codes

from wosplan.config import load_cell

ROBOTS = ("fr3", "lite6", "ur5")
HOMES = {r.id: [float(x) for x in r.home] for r in load_cell().robots}
EXAMPLES_PER_OPERATION = 20
WAYPOINT_EXAMPLES = 100
ERROR_STATUSES = {400, 404, 405, 409, 413, 422}
#: The contract's error codes (docs/contract.md) and the daemon's documented extensions (docs/api.md).
ERROR_CODES = documented_error_codes()
#: Codes the daemon sends although no document names them (none since the non-UTF-8 body fix, see
#: test_non_utf8_body_is_invalid_request).
KNOWN_BUG_CODES: set[str] = set()
FUZZ_SETTINGS = settings(
    max_examples=EXAMPLES_PER_OPERATION,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
)


def assert_error_shape(status: int, body: bytes) -> str:
    """A rejection is ``{"error": {"code", "message", "details"}}``; returns the code."""
    assert status in ERROR_STATUSES, (status, body[:300])
    doc = json.loads(body)
    assert set(doc) == {"error"}, doc
    err = doc["error"]
    assert set(err) == {"code", "message", "details"}, err
    assert err["code"] in ERROR_CODES | KNOWN_BUG_CODES, err
    assert isinstance(err["message"], str) and err["message"]
    assert isinstance(err["details"], dict)
    return err["code"]


@pytest.fixture(scope="module")
def lockstep() -> Iterator[Served]:
    """A paused lockstep daemon plus a ticker that advances its clock in 20 ms steps (so that gripper
    commands, which answer once the fingers stop, can finish); the ticker never lets a fuzzed
    ``/sim/resume`` free-run the clock for long."""
    with running_server() as served:
        stop = threading.Event()

        def tick() -> None:
            with httpx.Client(base_url=served.url, timeout=30) as c:
                while not stop.wait(0.01):
                    c.post("/v1/sim/advance", json={"seconds": 0.02})

        ticker = threading.Thread(target=tick, name="fuzz-ticker", daemon=True)
        ticker.start()
        try:
            yield served
        finally:
            stop.set()
            ticker.join(10)


def _operations(served: Served) -> list[Any]:
    spec = served.ok("GET", "/openapi.json")
    schema = schemathesis.openapi.from_dict(spec)
    return [r.ok() for r in schema.get_all_operations()]


def test_openapi_lists_every_route(lockstep):
    ops = {(o.method.upper(), o.path) for o in _operations(lockstep)}
    assert len(ops) >= 15, ops  # the contract's routes and the extensions (checked by name in tests/server)


def _floor_durations(body: Any) -> None:
    """Raise positive durations below 5 ms to 5 ms (see SANE_D: they can exhaust the machine's memory)."""
    wps = body.get("waypoints") if isinstance(body, dict) else None
    for wp in wps if isinstance(wps, list) else ():
        d = wp.get("duration") if isinstance(wp, dict) else None
        if isinstance(d, int | float) and not isinstance(d, bool) and 0 < d < 0.005:
            wp["duration"] = 0.005


def _fuzz_operation(lockstep: Served, op: Any, mode: Any, robot_ids: Any, seen: dict[str, int]) -> Any:
    @FUZZ_SETTINGS
    @given(case=op.as_strategy(generation_mode=mode), robot=robot_ids)
    def run(case: Any, robot: str | None) -> None:
        params = case.path_parameters or {}
        if robot is not None and "robot_id" in params:  # mostly real robots, so that moves run
            params["robot_id"] = robot
        if op.path == "/v1/sim/advance" and isinstance(case.body, dict):
            s = case.body.get("seconds")
            if isinstance(s, int | float) and not isinstance(s, bool) and math.isfinite(s) and s > 0.05:
                case.body["seconds"] = 0.05  # a valid but long advance would run the sim for hours
        _floor_durations(case.body)
        r = case.call(base_url=lockstep.url, timeout=60)
        assert r.status_code < 500, (op.method, case.formatted_path, case.body, r.status_code, r.text[:300])
        if r.status_code >= 400:
            code = assert_error_shape(r.status_code, r.content)
            seen[code] = seen.get(code, 0) + 1
        elif op.path != "/metrics":
            json.loads(r.content)
        seen[f"{r.status_code}"] = seen.get(f"{r.status_code}", 0) + 1

    return run


@pytest.mark.parametrize("mode", [schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE])
def test_schemathesis_every_operation(lockstep, log_guard, mode):
    """Every operation of /openapi.json, fuzzed: no 5xx, every 4xx in the error shape."""
    t0 = lockstep.now()
    seen: dict[str, int] = {}
    robot_ids = st.sampled_from([*ROBOTS, None])
    skipped = []
    for op in _operations(lockstep):
        try:
            _fuzz_operation(lockstep, op, mode, robot_ids, seen)()
        except Unsatisfiable:  # negative mode: an operation without inputs has nothing to break
            skipped.append(f"{op.method.upper()} {op.path}")
    print(
        f"\nschemathesis {mode.value}: {sum(v for k, v in seen.items() if k.isdigit())} calls, {seen}; "
        f"no negative data for {skipped}"
    )
    for must in ("rt-move-joint", "rt-move-cartesian", "gripper", "trace", "advance"):
        assert not any(must in k for k in skipped), skipped  # the operations with inputs were fuzzed
    assert any(k.startswith("4") for k in seen)  # the fuzzer did reach the validation
    lockstep.advance(1.0)
    for r in ROBOTS:
        lockstep.post(f"/v1/robots/{r}/reset")
        assert_within_limits(lockstep, r, t0)


# -- waypoint lists ---------------------------------------------------------------------------------
NASTY = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, 1e-300, 1e300, math.nan, math.inf, -math.inf]),
    st.integers(min_value=-(2**70), max_value=2**70),
)
SANE_Q = st.floats(min_value=-3.5, max_value=3.5)  # also beyond the joint limits
# Positive durations below 5 ms are left to test_rel_limits.py (a memory-capped subprocess): today
# some make the planner allocate tens of GB (the OOM killer took a fuzzing daemon at 24 GB RSS) or
# plan for minutes, which would take the shared CI machine down with it.
SANE_D = st.one_of(st.floats(min_value=0.005, max_value=0.02), st.floats(min_value=0.02, max_value=3.0))
NASTY_D = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).filter(lambda d: not 0 < d < 0.005),
    st.sampled_from([0.0, -0.0, -1e-300, 1e308, math.nan, math.inf, -math.inf]),
    st.integers(min_value=-(2**70), max_value=2**70).filter(lambda d: d <= 0 or d >= 1),
)
DURATION = st.one_of(SANE_D, SANE_D, SANE_D, NASTY_D, st.just("0.5"), st.none(), st.booleans())


@st.composite
def numbers(draw: Any, n: int, sane: Any, dirty: bool) -> list[Any]:
    """``n`` numbers: sane ones, and when ``dirty`` sometimes one or a few nasty values mixed in."""
    out = draw(st.lists(sane, min_size=n, max_size=n))
    if dirty and n and draw(st.booleans()):
        for _ in range(draw(st.integers(1, n))):
            out[draw(st.integers(0, n - 1))] = draw(NASTY)
    return out


@st.composite
def joint_request(draw: Any) -> tuple[str, dict[str, Any]]:
    robot = draw(st.sampled_from(ROBOTS))
    dof = 7 if robot == "fr3" else 6
    n = draw(st.one_of(st.integers(0, 6), st.just(MAX_WAYPOINTS + 1)))
    dirty = draw(st.integers(0, 2)) == 0  # a third of the requests carry nasty values
    q_len = draw(st.sampled_from([dof] * 6 + [0, dof - 1, dof + 1])) if dirty else dof
    dur = DURATION if dirty else SANE_D
    home = HOMES[robot]
    near = st.floats(min_value=-0.4, max_value=0.4)
    wps = [
        {
            "q": draw(numbers(q_len, SANE_Q, dirty))
            if dirty or draw(st.booleans())
            else [h + draw(near) for h in home],
            "duration": draw(dur),
        }
        for _ in range(min(n, 6))
    ]
    wps = (wps * (n // max(len(wps), 1) + 1))[:n] if wps else []
    body: dict[str, Any] = {"waypoints": wps}
    policy = draw(st.sampled_from([None, "reject", "stretch", "tail", "tail", "stretch", "Tail", 3]))
    if policy is not None:
        body["on_infeasible"] = policy
    return robot, body


@st.composite
def cartesian_request(draw: Any) -> tuple[str, dict[str, Any]]:
    robot = draw(st.sampled_from(ROBOTS))
    n = draw(st.integers(0, 4))
    dirty = draw(st.integers(0, 2)) == 0
    wps = []
    for _ in range(n):
        xyz = st.floats(min_value=-0.8, max_value=0.8)
        if draw(st.booleans()):
            pose: Any = draw(numbers(draw(st.sampled_from([6, 6, 6, 5, 7])) if dirty else 6, xyz, dirty))
        else:
            pose = {"position": draw(numbers(3, xyz, dirty)), "quaternion": draw(numbers(4, xyz, dirty))}
        wps.append({"pose": pose, "duration": draw(DURATION if dirty else SANE_D)})
    return robot, {"waypoints": wps, "on_infeasible": draw(st.sampled_from(["reject", "stretch", "tail"]))}


def _post_raw(served: Served, path: str, body: Any) -> httpx.Response:
    # json.dumps writes NaN / Infinity literals, which some clients send: the daemon must refuse them
    return served.post(path, content=json.dumps(body).encode(), headers={"Content-Type": "application/json"})


def test_random_waypoint_lists(lockstep, log_guard):
    t0 = lockstep.now()
    outcomes: dict[str, int] = {}

    @settings(
        max_examples=WAYPOINT_EXAMPLES,
        deadline=None,
        database=None,
        derandomize=True,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(req=st.one_of(joint_request(), cartesian_request()))
    def run(req: tuple[str, dict[str, Any]]) -> None:
        robot, body = req
        kind = "rt-move-joint" if any("q" in w for w in body["waypoints"]) else "rt-move-cartesian"
        try:
            r = _post_raw(lockstep, f"/v1/robots/{robot}/{kind}", body)
        except httpx.ReadTimeout:
            raise AssertionError(f"no answer within 30 s: {robot} {kind} {json.dumps(body)[:2000]}") from None
        assert r.status_code < 500, (robot, kind, r.status_code, r.text[:300], json.dumps(body)[:5000])
        if r.status_code == 200:
            ans = r.json()
            assert math.isfinite(ans["duration"]) and ans["duration"] > 0
            outcomes["ok"] = outcomes.get("ok", 0) + 1
            lockstep.advance(0.05)  # let the accepted motion run a little
        else:
            code = assert_error_shape(r.status_code, r.content)
            outcomes[code] = outcomes.get(code, 0) + 1

    run()
    print(f"\nwaypoint fuzz outcomes: {outcomes}")
    assert outcomes.get("invalid_request", 0) > 0
    lockstep.advance(1.0)
    for r in ROBOTS:
        lockstep.post(f"/v1/robots/{r}/stop")
    lockstep.advance(2.0)
    for r in ROBOTS:
        assert lockstep.state(r)["fault"] is None
        assert_within_limits(lockstep, r, t0)


def test_non_utf8_body_is_invalid_request(lockstep):
    for body in (b"\x84", b'{"waypoints": [\xff]}', b"\xff\xfe{}"):  # (the last: a UTF-16 mark)
        r = lockstep.post("/v1/robots/fr3/rt-move-joint", content=body)
        assert r.status_code == 400
        assert r.json()["error"]["code"] == "invalid_request", r.text
        assert "UTF-8" in r.json()["error"]["message"], r.text
