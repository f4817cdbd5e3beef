"""The teleoperation operator of ``wosplan bench e2e``'s ``teleop_stream`` scenario and of the
stream tests: a Cartesian figure-eight on FR3 and the paper's buffer of the last samples.

The path starts at the home pose and eases in over :data:`RAMP_S` (smoothstep: no jump in speed
or acceleration): a y-z figure-eight (12 x 8 cm) with an x sway and a yaw swing, about 0.27 m/s on
average and 0.4 m/s at the peak; FR3's joints reach about 1 rad/s on it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["RAMP_S", "W_OP", "buffer_times", "operator_pose", "stream_payload"]

#: Angular rate of the figure-eight [rad/s] and its ease-in [s].
W_OP, RAMP_S = 2.0, 1.0


def operator_pose(home: Sequence[float], t: float) -> list[float]:
    """The operator's pose ``[x, y, z, roll, pitch, yaw]`` (m, rad) ``t`` [s] after the start."""
    r = min(1.0, max(t, 0.0) / RAMP_S)
    s = r * r * (3.0 - 2.0 * r)
    out = [float(v) for v in home]
    out[0] += s * 0.03 * np.sin(0.5 * W_OP * t)
    out[1] += s * 0.12 * np.sin(W_OP * t)
    out[2] += s * 0.08 * np.sin(2.0 * W_OP * t)
    out[5] += s * 0.3 * np.sin(W_OP * t)
    return out


def buffer_times(k: int, rate: float, spacing: float, n: int = 5) -> np.ndarray:
    """Sample times [s after the start] in request ``k`` of a stream sent at ``rate`` [Hz]: the
    last ``n`` samples, ``spacing`` [s] apart, oldest first. A sample is taken every ``spacing``
    (the paper's 50 Hz loop appends to its 0.04 s buffer every other cycle), so consecutive
    requests share ``n - 1`` samples, or all ``n`` when the rate is above ``1 / spacing``."""
    per = max(1, round(spacing * rate))
    # whole sample indices times the spacing: a sample has the same value in every request
    return (k // per - np.arange(n - 1, -1, -1)) * spacing


def stream_payload(
    home: Sequence[float], k: int, rate: float, spacing: float, *, delay: float | None, t0: float = 0.0
) -> dict[str, Any]:
    """Request ``k``'s ``rt-move-cartesian`` payload (``tail``): durations ``spacing``, or with
    ``delay`` [s] timestamps ``t0 + sample time + delay`` on the robot clock."""
    taus = buffer_times(k, rate, spacing)
    if delay is None:
        wps = [{"pose": operator_pose(home, t), "duration": spacing} for t in taus]
    else:
        wps = [{"pose": operator_pose(home, t), "time": t0 + float(t) + delay} for t in taus]
    return {"waypoints": wps, "on_infeasible": "tail"}
