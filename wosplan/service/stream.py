"""Stream timing: a request's waypoint times on the control grid, and continuations of a stream.

The dispatcher only samples at ticks, so the service puts every waypoint of an ``rt-move`` on a
tick: the durations it plans with are whole tick counts times the control period, computed from
integer tick indices (never float differences, so that a stream's duration vectors repeat bit for
bit and hit the planner's structure cache).

Duration form (the paper's): a request whose leading waypoints equal the trailing waypoints of
the previous request (a teleoperation buffer that dropped its oldest ``s`` samples and appended
``s`` new ones) *continues* it: the shared waypoints keep the previous request's ticks and the new
ones follow the last of them by their own durations. Without this, each request's times would
count from its own switch tick, whose phase against the client's clock moves with every reply
delay; the plan would then have to change speed abruptly at every switch. A request that does not
continue the previous one (or whose continued schedule would be more than :data:`MAX_LATE`
earlier or :data:`MAX_AHEAD` later than where the request's own durations put it) counts from the
switch tick, as the paper does.

Both forms drop a waypoint due less than one control period after the switch tick (it cannot be
reached on time); the next one absorbs the difference. If none is left, the last is kept one period
out and the planner's policy lengthens as needed.

:class:`StreamClock` with ``grid=False`` reproduces the paper's form exactly (durations as sent,
timestamps as float differences, no continuation): the baseline the benchmarks compare with.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["MAX_AHEAD", "MAX_LATE", "SLOW", "StreamClock", "StreamTiming", "neighbours", "tick_count"]

#: How much later [s] than the continued schedule a request's own durations may put its last
#: waypoint (counted from its switch tick: the request arrived late). The shared waypoints keep
#: their times and those already due are dropped; beyond it the request starts a new rhythm (a
#: client that re-sends a slow move's target must not pin it to the old schedule).
MAX_LATE = 0.3
#: How much later [s] the continued schedule may be than the request's own (the stream's first
#: request was slow to arrive): beyond it the stream starts again from the switch tick, which bounds
#: the lag a slow first reply leaves. While the arm is slow (:data:`SLOW`), where a new phase costs
#: nothing, one control period: a stream that starts from rest settles on its quickest reply.
MAX_AHEAD = 0.06
#: Below this share of every joint's v_max the arm counts as slow.
SLOW = 0.05
#: Tolerance on waypoint values (the client's numbers) for a continuation match.
MATCH_ATOL = 1e-9
#: Relative tolerance for a duration or time to count as a whole number of ticks.
_TICK_RTOL = 1e-6


def tick_count(d: float, hz: float) -> int | None:
    """``d`` [s] as whole control periods at ``hz`` [Hz], or None when it is not a whole number of
    them (to a relative ``_TICK_RTOL``): the one rule for what lies on the control grid."""
    x = d * hz
    if not math.isfinite(x) or abs(x) >= 2.0**62:
        return None  # (the service caps durations far below; as sent, as numpy's check did)
    k = round(x)  # half to even, as np.rint
    return k if abs(x - k) <= _TICK_RTOL * max(1.0, x) else None


def _whole_ticks(D: np.ndarray, hz: float) -> list[int] | None:
    """Each of the durations ``D`` [s] in control periods (:func:`tick_count`), or None when one is
    off the grid."""
    out = []
    for d in D.tolist():
        k = tick_count(d, hz)
        if k is None:
            return None
        out.append(k)
    return out


@dataclass(frozen=True)
class StreamTiming:
    """How a request is timed: ``keep`` (bool, per sent waypoint), the ``durations`` [s] of the
    kept ones from the switch tick, ``dropped`` (waypoints already due), ``shift`` (s when the
    request continues the previous one, else None), ``ticks`` (absolute tick index of every
    sent waypoint, None off the grid) and ``follows``: the request's leading waypoints (two or
    more) are the running previous request's trailing ones (a stream), whether or not it keeps
    that schedule."""

    keep: np.ndarray
    durations: np.ndarray
    dropped: int
    shift: int | None
    ticks: np.ndarray | None
    follows: bool = False


@dataclass
class _Sent:
    keys: list[Sequence[float]]  # the client's waypoint values, a sequence of numbers each
    ticks: list[int]  # absolute tick of each waypoint
    switch: int  # the switch tick it was planned from
    motion_id: str


def _same(a: Sequence[float], b: Sequence[float]) -> bool:
    """Two waypoints' values equal within MATCH_ATOL (a stream repeats them bit for bit). The
    values are finite (the service validated them): ``==`` would match an infinity with itself."""
    return a == b or (len(a) == len(b) and all(abs(x - y) <= MATCH_ATOL for x, y in zip(a, b, strict=True)))


class StreamClock:
    """One robot's stream timing (used from its planning thread only).

    control_hz: the dispatcher rate [Hz]. grid: put times on ticks and continue streams (default);
    False: the paper's form (the baseline).

    A request has a handful of waypoints, so the timing is worked out in Python integers and floats:
    numpy's per-call cost would be most of it. The durations are the same float operations either
    way (an integer tick count times the period), so their bytes are what the structure cache saw.
    """

    def __init__(self, control_hz: float, *, grid: bool = True) -> None:
        self.control_hz = float(control_hz)
        self.dt = 1.0 / self.control_hz
        self.grid = bool(grid)
        self._last: _Sent | None = None
        self.continued = 0  # requests that continued the previous one

    # -- the two forms -----------------------------------------------------------------------------
    def durations(
        self,
        keys: Sequence[Sequence[float]] | np.ndarray,
        D: np.ndarray,
        switch: int,
        active_id: str | None,
        *,
        slow: bool = False,
    ) -> StreamTiming:
        """Duration form: ``keys`` the client's values of each waypoint (N sequences of numbers, or
        an (N, k) array), ``D`` (N,) durations [s], ``switch`` the reserved tick index,
        ``active_id`` the motion running (or about to) there, ``slow`` whether the arm moves
        slowly there (see :data:`MAX_AHEAD`)."""
        if not self.grid:
            return StreamTiming(np.ones(D.size, dtype=bool), D, 0, None, None)
        k = _whole_ticks(D, self.control_hz)
        if k is None or min(k) < 1:
            return StreamTiming(np.ones(D.size, dtype=bool), D, 0, None, None)  # off the grid: as sent
        ticks = list(itertools.accumulate(k, initial=switch))[1:]
        shift, follows = None, False
        prev = self._last
        if prev is not None and prev.motion_id == active_id:
            shift, anchored, follows = self._continuation(_rows(keys), k, prev, ticks[-1], slow)
            if shift is not None:
                ticks = anchored
        return self._from_ticks(ticks, switch, shift, follows)

    def times(self, T: np.ndarray, switch: int, t_switch: float) -> StreamTiming:
        """Timestamped form: ``T`` (N,) robot-clock times [s], rounded to ticks."""
        if self.grid:
            hz = self.control_hz
            ticks = [round(t * hz) for t in T.tolist()]
            if all(a < b for a, b in itertools.pairwise(ticks)):
                return self._from_ticks(ticks, switch, None)
            # two times within one tick: left as sent, so validation names the short duration
        keep = t_switch + self.dt - 1e-9 < T
        if not keep.any():
            keep = np.zeros(T.size, dtype=bool)
            keep[-1] = True
            return StreamTiming(keep, np.array([self.dt]), T.size - 1, None, None)
        Tk = T[keep]
        return StreamTiming(keep, np.diff(np.concatenate(([t_switch], Tk))), int((~keep).sum()), None, None)

    def commit(
        self, keys: Sequence[Sequence[float]] | np.ndarray, timing: StreamTiming, switch: int, motion_id: str
    ) -> None:
        """Remember a request that was installed (the next one may continue it)."""
        if timing.ticks is None:
            self._last = None
            return
        if timing.shift is not None:
            self.continued += 1
        self._last = _Sent(_rows(keys), timing.ticks.tolist(), switch, motion_id)

    def forget(self) -> None:
        """Start over (a stop, a reset)."""
        self._last = None

    # -- internals ---------------------------------------------------------------------------------
    def _continuation(
        self, keys: list[Sequence[float]], k: list[int], prev: _Sent, own_last: int, slow: bool
    ) -> tuple[int | None, list[int], bool]:
        """The shift s whose overlap matches (the one whose schedule is nearest to the request's own,
        within MAX_LATE / MAX_AHEAD), the anchored ticks (``(None, [])`` if none), and whether any
        shift's overlap of two or more waypoints has the previous request's values (spacing and
        schedule aside)."""
        n, m_prev = len(keys), len(prev.keys)
        ticks = prev.ticks
        late = math.floor(MAX_LATE * self.control_hz + 1e-9)
        ahead = 1 if slow else math.floor(MAX_AHEAD * self.control_hz + 1e-9)
        best: tuple[int, int, list[int]] | None = None
        follows = False
        for s in range(m_prev):
            m = min(m_prev - s, n)  # shared waypoints
            if not all(_same(keys[i], prev.keys[s + i]) for i in range(m)):
                continue
            follows = follows or m >= 2  # (one shared waypoint: a path that starts at the last target)
            # the shared waypoints must keep the previous request's spacing
            if any(ticks[s + i] - ticks[s + i - 1] != k[i] for i in range(1, m)):
                continue
            anchored = ticks[s : s + m]
            for i in range(m, n):
                anchored.append(anchored[-1] + k[i])
            drift = anchored[-1] - own_last  # > 0: the continued schedule is the later one
            if -late <= drift <= ahead and (best is None or abs(drift) < best[0]):
                best = (abs(drift), s, anchored)
        if best is None:
            return None, [], follows
        return best[1], best[2], True

    def _from_ticks(
        self, ticks: list[int], switch: int, shift: int | None, follows: bool = False
    ) -> StreamTiming:
        first = switch + 1
        keep = [t >= first for t in ticks]
        kept = [t for t in ticks if t >= first] or [first]
        if not any(keep):
            keep[-1] = True
        dt = self.dt
        # an integer count times the period, as numpy's int64 * float64: the same bytes
        D = np.array([(b - a) * dt for a, b in itertools.pairwise([switch, *kept])])
        return StreamTiming(
            np.array(keep), D, len(ticks) - len(kept), shift, np.array(ticks, dtype=np.int64), follows
        )


def _rows(keys: Sequence[Sequence[float]] | np.ndarray) -> list[Sequence[float]]:
    return keys.tolist() if isinstance(keys, np.ndarray) else list(keys)


def neighbours(durations: np.ndarray, tail_extension: float, control_hz: float) -> list[np.ndarray]:
    """The duration vectors a stream's next request will most likely plan with, given this one's
    (on the grid, ``tail_extension`` [s] added to the last segment by the ``tail`` policy): the
    first segment a tick shorter or longer (the switch tick's phase moves with reply delays), and
    the tail one power-of-two step longer or shorter (the operator speeds up or slows down); with
    no tail yet, tails of 1, 2 and 4 periods (the stopping bound's first steps from rest). Built
    with the same float operations as the stream timing and the tail policy, so that they are the
    very bytes those will look up. Empty off the grid."""
    dt = 1.0 / control_hz
    whole = _whole_ticks(np.asarray(durations), control_hz)
    ext = round(tail_extension * control_hz)
    if whole is None or ext < 0 or whole[-1] - ext < 1:
        return []
    base = np.asarray(whole, dtype=np.int64)
    base[-1] -= ext
    out = []
    # without a tail (a stream speeding up from rest) the next tails are the ladder's first steps
    grow = ((0, 2 * ext),) if ext else ((0, 1), (0, 2), (0, 4))
    for first, k in ((-1, ext), (1, ext), *grow, (0, ext // 2)):
        t = base.copy()
        t[0] += first
        if t[0] < 1 or (first == 0 and k == ext):
            continue
        D = t * dt
        if k:
            D[-1] = D[-1] + k * dt  # as the tail policy lengthens: the same bytes
        out.append(D)
    return out
