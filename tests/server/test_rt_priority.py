"""``wosplan serve --rt-priority N``: the dispatchers at N, the physics at N - 1, the event loop at
N - 2, the planning threads at N - 3, everything else at normal priority (read from /proc for each
thread of the daemon and its physics process)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from wosplan.bench._common import spawn_daemon
from wosplan.dispatch.priority import realtime_allowed

pytestmark = pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="Linux /proc")

SCHED_OTHER, SCHED_FIFO = 0, 1  # /proc/<pid>/task/<tid>/stat field 41


def _threads(pid: int) -> dict[int, tuple[str, int, int]]:
    """tid -> (name, policy, rt priority) of every thread of ``pid``."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
            name = (task / "comm").read_text().strip()
        except OSError:  # the thread ended meanwhile
            continue
        rest = stat[stat.rindex(")") + 2 :].split()
        out[int(task.name)] = (name, int(rest[38]), int(rest[37]))  # fields 41 and 40
    return out


def _children(pid: int) -> list[int]:
    out = []
    for proc in Path("/proc").iterdir():
        try:
            stat = (proc / "stat").read_text() if proc.name.isdigit() else ""
        except OSError:
            continue
        if stat and int(stat[stat.rindex(")") + 2 :].split()[1]) == pid:  # field 4: the parent
            out.append(int(proc.name))
    return out




def test_the_request_path_runs_fifo_below_the_dispatchers() -> None:
    with spawn_daemon(extra_args=("--rt-priority", "5")) as d:
        # a move starts fr3's planning thread (it starts on the first request)
        home = httpx.get(f"{d.url}/v1/robots/fr3/state", timeout=30).json()["pose"]
        r = httpx.post(f"{d.url}/v1/robots/fr3/rt-move-cartesian", timeout=30,
                       json={"waypoints": [{"pose": home, "duration": 0.5}]})  # fmt: skip
        assert r.status_code == 200, r.text
        threads = _threads(d.pid)
        physics = [t for child in _children(d.pid) for t in _threads(child).values()]
    prios = sorted((policy, prio) for _, policy, prio in threads.values())
    if not realtime_allowed(5):  # refused (no CAP_SYS_NICE, an rtprio limit below 5): all normal
        assert set(prios) == {(SCHED_OTHER, 0)}
        return
    assert threads[d.pid][1:] == (SCHED_FIFO, 3)  # the main thread runs uvicorn's event loop
    fifo = [p for p in prios if p[0] == SCHED_FIFO]
    # fr3's planning thread (the others start on their robot's first request), the event loop,
    # one dispatcher thread per robot; every other thread (asyncio's, libuv's, the grippers', ...)
    # stays normal
    assert fifo == [(SCHED_FIFO, 2), (SCHED_FIFO, 3)] + [(SCHED_FIFO, 5)] * 3, prios
    assert (SCHED_FIFO, 4) in {(p, q) for _, p, q in physics}  # the physics process, one below
