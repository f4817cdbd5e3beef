"""StreamClock: waypoint times on the control grid, and a stream's continuations."""

from __future__ import annotations

import numpy as np

from wosplan.service.stream import MATCH_ATOL, MAX_AHEAD, MAX_LATE, StreamClock, tick_count

HZ = 100.0


def _keys(first: int, n: int = 5) -> np.ndarray:
    """Waypoint values of samples first .. first + n - 1 (2 numbers each)."""
    i = np.arange(first, first + n, dtype=float)
    return np.stack((i, -i), axis=1)


def _installed(clock: StreamClock, keys: np.ndarray, switch: int, motion: str, active: str | None = None):
    t = clock.durations(keys, np.full(len(keys), 0.04), switch, active)
    clock.commit(keys, t, switch, motion)
    return t


def test_durations_are_whole_ticks_from_the_switch_tick() -> None:
    t = StreamClock(HZ).durations(_keys(0), np.full(5, 0.04), 100, None)
    assert t.shift is None and t.keep.all() and t.dropped == 0
    assert t.ticks.tolist() == [104, 108, 112, 116, 120]
    # integer tick counts times the period: bit-identical vectors for the structure cache
    assert t.durations.tobytes() == (np.full(5, 4) * (1.0 / HZ)).tobytes()


def test_a_shifted_buffer_keeps_the_previous_schedule_whatever_its_switch_tick() -> None:
    clock = StreamClock(HZ)
    _installed(clock, _keys(0), 100, "m1")
    for switch in (103, 104, 105, 106):  # the reply delay moves the switch tick
        t = clock.durations(_keys(1), np.full(5, 0.04), switch, "m1")
        assert t.shift == 1
        assert t.ticks.tolist() == [108, 112, 116, 120, 124]
        assert t.durations.tobytes() == (np.diff([switch, 108, 112, 116, 120, 124]) * (1.0 / HZ)).tobytes()
    # a lost request: two new samples
    t = clock.durations(_keys(2), np.full(5, 0.04), 108, "m1")
    assert t.shift == 2 and t.ticks.tolist() == [112, 116, 120, 124, 128]
    # the same buffer again (a client sending faster than it samples)
    t = clock.durations(_keys(0), np.full(5, 0.04), 102, "m1")
    assert t.shift == 0 and t.ticks.tolist() == [104, 108, 112, 116, 120]


def test_waypoints_due_within_a_tick_of_the_switch_are_dropped() -> None:
    clock = StreamClock(HZ)
    _installed(clock, _keys(0), 100, "m1")
    t = clock.durations(_keys(1), np.full(5, 0.04), 108, "m1")  # 108: the first shared one is due now
    assert t.dropped == 1 and t.keep.tolist() == [False, True, True, True, True]
    assert np.allclose(t.durations, [0.04, 0.04, 0.04, 0.04])


def test_no_continuation_without_a_match_or_when_it_would_drift() -> None:
    clock = StreamClock(HZ)
    _installed(clock, _keys(0), 100, "m1")
    assert clock.durations(_keys(10), np.full(5, 0.04), 104, "m1").shift is None  # other waypoints
    assert clock.durations(_keys(1), np.full(5, 0.04), 104, "m2").shift is None  # another motion runs
    assert clock.durations(_keys(1), np.full(5, 0.04), 104, None).shift is None  # none runs
    late = 104 + round(MAX_LATE * HZ)  # a late reply: continued, the due waypoints dropped
    t = clock.durations(_keys(1), np.full(5, 0.04), late, "m1")
    assert t.shift == 1 and t.dropped == 4 and t.ticks[-1] == 124
    t = clock.durations(_keys(1), np.full(5, 0.04), late + 1, "m1")  # the same buffer long after
    assert t.shift is None and t.ticks[0] == late + 5
    # the continued schedule may lag the request's own by MAX_AHEAD at most (a slow first reply)
    ahead = 104 - round(MAX_AHEAD * HZ)
    assert clock.durations(_keys(1), np.full(5, 0.04), ahead, "m1").shift == 1
    assert clock.durations(_keys(1), np.full(5, 0.04), ahead - 1, "m1").shift is None
    # the shared waypoints must keep their spacing
    D = np.array([0.04, 0.05, 0.04, 0.04, 0.04])
    assert clock.durations(_keys(1), D, 104, "m1").shift is None


def test_off_grid_durations_and_the_paper_form_are_planned_as_sent() -> None:
    D = np.array([0.045, 0.04, 0.04])
    t = StreamClock(HZ).durations(_keys(0, 3), D, 7, None)
    assert t.ticks is None and t.durations is D
    paper = StreamClock(HZ, grid=False)
    _installed(paper, _keys(0), 100, "m1")
    t = paper.durations(_keys(1), np.full(5, 0.04), 104, "m1")
    assert t.shift is None and t.ticks is None and np.array_equal(t.durations, np.full(5, 0.04))


def test_timestamps_are_rounded_to_ticks() -> None:
    clock = StreamClock(HZ)
    T = np.array([1.0432, 1.0831, 1.1229, 1.1634])
    t = clock.times(T, 100, 1.0)
    assert t.ticks.tolist() == [104, 108, 112, 116]
    assert t.durations.tobytes() == (np.full(4, 4) * (1.0 / HZ)).tobytes()
    late = clock.times(T, 108, 1.08)
    assert late.dropped == 2 and np.allclose(late.durations, [0.04, 0.04])
    gone = clock.times(T, 200, 2.0)  # all due: the last one is kept a period out
    assert gone.dropped == 3 and np.allclose(gone.durations, [0.01])
    # two times within one tick are left as sent (validation names the short duration)
    t = clock.times(np.array([1.041, 1.043]), 100, 1.0)
    assert t.ticks is None and np.allclose(t.durations, [0.041, 0.002])
    # the paper form: float differences from the switch tick
    t = StreamClock(HZ, grid=False).times(T, 100, 1.0)
    assert t.ticks is None and np.allclose(t.durations, np.diff(np.concatenate(([1.0], T))))


def test_a_slow_arm_moves_a_late_started_stream_onto_a_quicker_reply() -> None:
    clock = StreamClock(HZ)
    _installed(clock, _keys(0), 100, "m1")  # the first reply was slow
    # a quicker one, 2 periods earlier against its own schedule: kept while the arm moves fast ...
    assert clock.durations(_keys(1), np.full(5, 0.04), 102, "m1").shift == 1
    # ... a new phase while it is slow, where that costs nothing
    t = clock.durations(_keys(1), np.full(5, 0.04), 102, "m1", slow=True)
    assert t.shift is None and t.ticks[0] == 106
    assert clock.durations(_keys(1), np.full(5, 0.04), 103, "m1", slow=True).shift == 1


def test_neighbours_are_the_bytes_the_next_request_looks_up() -> None:
    from wosplan.planning.policies import _with_tail
    from wosplan.service.stream import neighbours

    clock = StreamClock(HZ)
    _installed(clock, _keys(0), 100, "m1")
    now = clock.durations(_keys(1), np.full(5, 0.04), 104, "m1")  # first segment 4 ticks
    tailed = _with_tail(now.durations, 1.0 / HZ, 4)
    near = {d.tobytes() for d in neighbours(tailed, 4 / HZ, HZ)}
    assert tailed.tobytes() not in near  # itself is cached already
    # the next request one tick earlier or later (its reply delay moved the switch tick), with
    # the same tail, or the same phase with the tail one step longer or shorter
    for switch, k in ((105, 4), (103, 4), (104, 8), (104, 2)):
        t = clock.durations(_keys(1), np.full(5, 0.04), switch, "m1")
        assert _with_tail(t.durations, 1.0 / HZ, k).tobytes() in near, (switch, k)
    assert neighbours(np.array([0.0401, 0.04]), 0.0, HZ) == []  # off the grid: nothing to guess
    # no tail yet (a stream speeding up from rest): the tail policy's first lengths, 1, 2 and 4
    # periods, are among the guesses, each as the very bytes the tail policy looks up
    rest = {d.tobytes() for d in neighbours(now.durations, 0.0, HZ)}
    for k in (1, 2, 4):
        assert _with_tail(now.durations, 1.0 / HZ, k).tobytes() in rest, k


def test_switch_lead_follows_the_plan_times_but_not_one_stall() -> None:
    from wosplan.service.robot import SWITCH_LEAD_MAX, SWITCH_LEAD_MIN, switch_lead

    steady = [0.0005] * 15
    lead = switch_lead(steady)
    assert SWITCH_LEAD_MIN <= lead < 0.004
    assert switch_lead([*steady, 0.3]) == lead  # one stalled plan: the next switch ticks stay near
    assert switch_lead(steady[:10] + [0.008] * 6) > 0.02  # a slower machine: the lead grows
    assert switch_lead([1.0] * 16) == SWITCH_LEAD_MAX


def test_retry_lead_doubles_up_to_the_cap_but_always_covers_the_replan() -> None:
    from wosplan.service.robot import LATE_RETRY_MARGIN, SWITCH_LEAD_MAX, retry_lead

    assert retry_lead(0.004, 0.001) == 0.008  # doubled: more than twice the plan time needs
    assert retry_lead(0.004, 0.005) == 2 * 0.005 + LATE_RETRY_MARGIN  # the replan's own need
    lead = 0.004
    for _ in range(10):
        lead = retry_lead(lead, 0.001)
    assert lead == SWITCH_LEAD_MAX  # capped: a retry never starts the motion far later than asked
    assert retry_lead(SWITCH_LEAD_MAX, 0.04) == 2 * 0.04 + LATE_RETRY_MARGIN  # a slow plan's need wins
    assert retry_lead(0.082, 0.001) == 0.082  # a retry after one never starts sooner


def test_service_limits_refuse_an_unknown_stream_timing() -> None:
    import pytest

    from wosplan.errors import ValidationError
    from wosplan.service.robot import ServiceLimits

    assert ServiceLimits().stream_timing == "grid"
    with pytest.raises(ValidationError, match="stream_timing"):
        ServiceLimits(stream_timing="sometimes")


def test_waypoints_match_within_the_tolerance_as_tuples_or_arrays() -> None:
    for as_rows in (False, True):  # an (N, k) array (joint moves) or a tuple per waypoint (poses)
        def keys(first: int, noise: float = 0.0, rows: bool = as_rows):
            k = _keys(first) + noise
            return [tuple(r) for r in k.tolist()] if rows else k

        clock = StreamClock(HZ)
        t = clock.durations(keys(0), np.full(5, 0.04), 100, None)
        clock.commit(keys(0), t, 100, "m1")
        assert clock.durations(keys(1, 0.5 * MATCH_ATOL), np.full(5, 0.04), 104, "m1").shift == 1
        assert clock.durations(keys(1, 2 * MATCH_ATOL), np.full(5, 0.04), 104, "m1").shift is None
        # waypoints of another size never match
        wide = np.concatenate((_keys(1), np.zeros((5, 1))), axis=1)
        assert clock.durations(wide, np.full(5, 0.04), 104, "m1").shift is None


def test_non_finite_or_huge_durations_are_off_the_grid_not_an_error() -> None:
    """The service refuses them before; the clock itself plans them as sent, as numpy's check did."""
    for d in (np.inf, np.nan, 1e300):
        D = np.array([0.04, d])
        t = StreamClock(HZ).durations(_keys(0, 2), D, 5, None)
        assert t.ticks is None and t.durations is D and t.keep.all()


def test_a_request_that_shares_the_running_one_s_waypoints_follows_it_continued_or_not() -> None:
    clock = StreamClock(HZ)
    _installed(clock, _keys(0), 100, "m1")
    assert clock.durations(_keys(1), np.full(5, 0.04), 104, "m1").follows  # continued
    late = clock.durations(_keys(1), np.full(5, 0.04), 104 + round(MAX_LATE * HZ) + 1, "m1")
    assert late.shift is None and late.follows  # a new rhythm, but still the stream
    D = np.array([0.04, 0.05, 0.04, 0.04, 0.04])  # another spacing: not continued, yet a stream
    t = clock.durations(_keys(1), D, 104, "m1")
    assert t.shift is None and t.follows
    assert not clock.durations(_keys(10), np.full(5, 0.04), 104, "m1").follows  # other waypoints
    assert not clock.durations(_keys(1), np.full(5, 0.04), 104, "m2").follows  # another motion runs


def test_tick_count_is_the_one_rule_for_what_lies_on_the_grid() -> None:
    assert tick_count(0.04, 100.0) == 4
    assert tick_count(0.12, 100.0) == 12  # 0.12 * 100 = 12.000000000000002
    assert tick_count(0.08 + 4e-9, 100.0) == 8  # within the relative tolerance (x 8 ticks)
    assert tick_count(0.045, 100.0) is None
    assert tick_count(0.04 + 2e-7, 100.0) is None
    assert tick_count(float("nan"), 100.0) is None and tick_count(float("inf"), 100.0) is None
    from wosplan.service.stream import _whole_ticks  # (the stream clock's and neighbours' one reading)

    assert _whole_ticks(np.array([0.04, 0.12]), 100.0) == [4, 12]
    assert _whole_ticks(np.array([0.04, 0.045]), 100.0) is None
