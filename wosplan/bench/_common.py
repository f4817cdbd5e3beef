"""What every bench module shares: timing summaries, the machine, a daemon (or any server) in a
child process, the Prometheus text of ``/metrics``, and ``/proc`` readers.

A new bench module (``wosplan.bench.<name>``) imports from here, never another bench module's
private names (``tests/bench/test_bench_common.py`` checks), and registers itself by exposing
``add_parser(subparsers)`` and adding its name to :data:`wosplan.bench.cli.MODULES`. Typical use::

    from wosplan.bench._common import spawn_daemon, dispatch_metrics, lateness_delta, summarize

    with spawn_daemon() as d:               # `wosplan serve` on a free loopback port
        m0 = dispatch_metrics(httpx.get(d.url + "/metrics").text)
        ...                                 # drive d.url / d.ws_url, time with perf_counter
        m1 = dispatch_metrics(httpx.get(d.url + "/metrics").text)
    figures = {"latency": summarize(times_ms), "dispatch": lateness_delta(m0["fr3"], m1["fr3"])}

Everything here imports only numpy and :mod:`wosplan.errors` at module level, so importing a
bench module stays cheap (``import wosplan.bench.qp`` loads no simulator).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wosplan.drivers.libfranka.simulator import die_with_parent
from wosplan.errors import UnknownRobotError, ValidationError, WosplanError

__all__ = [
    "PERCENTILES",
    "Daemon",
    "child_pids",
    "dispatch_metrics",
    "format_summary",
    "free_port",
    "histogram_text",
    "lateness_delta",
    "machine_info",
    "normal_priority_here",
    "paced",
    "parse_metrics",
    "proc_cpu",
    "realtime_clients",
    "robot_config",
    "rss_bytes",
    "script_main",
    "serve_child",
    "spawn_daemon",
    "stat_fields",
    "strict_json",
    "summarize",
    "summary_header",
]

# -- timing summaries ------------------------------------------------------------------------------
#: The percentiles a summary reports unless told otherwise.
PERCENTILES = (50, 90, 99)


def summarize(
    values_ms: Sequence[float] | np.ndarray,
    percentiles: Sequence[int] = PERCENTILES,
    *,
    allow_empty: bool = False,
) -> dict[str, float]:
    """``{"n", "min_ms", "p50_ms", ..., "max_ms", "mean_ms"}`` of timings [ms] (one ``p<q>_ms`` per
    entry of ``percentiles``).

    Raises :class:`ValidationError` for a non-finite sample, and for an empty one unless
    ``allow_empty`` (then every figure but ``n`` is ``nan``).
    """
    v = np.asarray(values_ms, dtype=float).reshape(-1)
    if v.size == 0 and not allow_empty:
        raise ValidationError("cannot summarise an empty sample", field="samples")
    if not np.all(np.isfinite(v)):
        raise ValidationError("timings must be finite", field="samples")
    empty = v.size == 0
    out: dict[str, float] = {"n": int(v.size), "min_ms": math.nan if empty else float(v.min())}
    for p in percentiles:
        out[f"p{p}_ms"] = math.nan if empty else float(np.percentile(v, p))
    out["max_ms"] = math.nan if empty else float(v.max())
    out["mean_ms"] = math.nan if empty else float(v.mean())
    return out


def format_summary(name: str, s: dict[str, float], width: int = 22) -> str:
    """One aligned text line: ``name  min  p50  p90  p99  max`` [ms]."""
    cols = "  ".join(f"{s[k]:9.3f}" for k in ("min_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms"))
    return f"{name:<{width}s}{cols}"


def summary_header(width: int = 22) -> str:
    """The header line matching :func:`format_summary`."""
    cols = "  ".join(f"{k:>9s}" for k in ("min ms", "p50 ms", "p90 ms", "p99 ms", "max ms"))
    return f"{'':<{width}s}{cols}"


def histogram_text(values_ms: Sequence[float] | np.ndarray, bins: int = 20, width: int = 50) -> str:
    """A text histogram of timings [ms]: one line per bin, ``[lo, hi) count bar``.

    Bins span the 0th to 99th percentile (the slowest 1 % share one overflow line), so a few
    outliers do not squash the body of the distribution.
    """
    v = np.asarray(values_ms, dtype=float).reshape(-1)
    if v.size == 0:
        return "(no samples)"
    lo, hi = float(v.min()), float(np.percentile(v, 99))
    if hi <= lo:
        hi = lo + max(abs(lo) * 1e-3, 1e-6)
    edges = np.linspace(lo, hi, bins + 1)
    counts, _ = np.histogram(np.clip(v, lo, hi), edges)
    over = int((v > hi).sum())
    counts[-1] -= over  # clipped overflow is shown on its own line
    top = max(int(counts.max()), over, 1)
    lines = []
    for i, c in enumerate(counts):
        bar = "#" * round(width * int(c) / top)
        lines.append(f"{edges[i]:9.3f} - {edges[i + 1]:9.3f} ms {int(c):6d} {bar}")
    if over:
        lines.append(f"{'> ' + format(hi, '.3f'):>21s} ms {over:6d} {'#' * round(width * over / top)}")
    return "\n".join(lines)


def paced(rate: float, seconds: float) -> Iterator[tuple[int, float]]:
    """``(k, t_k)`` for k < seconds * rate, sleeping until each perf_counter deadline t_k.

    Bounded in time too: stops at 2 * seconds + 2 s of wall time even if replies fall behind (a
    request whose slot has passed is sent at once, never skipped, so every slot is a sample).
    """
    t0 = time.perf_counter()
    stop_at = t0 + 2.0 * seconds + 2.0
    for k in range(max(1, round(seconds * rate))):
        t_k = t0 + k / rate
        now = time.perf_counter()
        if now > stop_at:
            return
        wait = t_k - now
        if wait > 0:
            time.sleep(wait)
        yield k, t_k


def strict_json(x: Any) -> Any:
    """``x`` with every non-finite float replaced by None, so that it dumps as strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: strict_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [strict_json(v) for v in x]
    return x


# -- the machine and the cell ------------------------------------------------------------------------
def machine_info() -> dict[str, Any]:
    """Where the figures come from: CPU model, cores, Python and library versions."""
    from importlib.metadata import PackageNotFoundError, version

    import scipy

    cpu = platform.processor() or platform.machine()
    fields: dict[str, str] = {}
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as fh:
        for line in fh:
            key, sep, value = line.partition(":")
            if sep and key.strip().lower() not in fields:
                fields[key.strip().lower()] = value.strip()
    for key in ("model name", "hardware", "model"):  # x86, then ARM boards (Pi, Jetson)
        if fields.get(key):
            cpu = fields[key]
            break
    try:
        osqp_version = version("osqp")
    except PackageNotFoundError:  # metadata missing in odd installs: ask the module
        import osqp

        osqp_version = getattr(osqp, "__version__", "unknown")
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "osqp": osqp_version,
    }


def robot_config(robot_id: str) -> Any:
    """The default cell's robot ``robot_id``; :class:`UnknownRobotError` naming the known ones."""
    from wosplan.config import load_cell

    cell = load_cell()
    for r in cell.robots:
        if r.id == robot_id:
            return r
    known = ", ".join(r.id for r in cell.robots)
    raise UnknownRobotError(f"no robot {robot_id!r} in the default cell (known: {known})", robot=robot_id)


# -- servers in a child process ----------------------------------------------------------------------
def free_port() -> int:
    """A free TCP port on 127.0.0.1 (free when asked; bind it soon)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


#: Environment variables of ``wosplan serve`` a spawned daemon must not inherit (it gets what it needs
#: as arguments).
SCRUB_ENV = ("WOSPLAN_TOKEN", "WOSPLAN_CLOCK", "WOSPLAN_GUI", "WOSPLAN_HOST", "WOSPLAN_PORT")


@contextlib.contextmanager
def realtime_clients(rt_priority: int | None) -> Iterator[int | None]:
    """For a bench of ``wosplan serve --rt-priority N``: this thread, and the threads it starts
    (the clients' sockets), at ``SCHED_FIFO`` with the daemon's event loop
    (:func:`~wosplan.dispatch.priority.request_priorities`), which it yields; restored on exit.
    Children started under :func:`normal_priority_here` (:func:`serve_child` does) begin at
    normal priority and take their own (the daemon from ``--rt-priority``, the echo server from
    its own option). A no-op that yields None when the event loop gets no priority (None, N < 3,
    or N refused by the OS).

    Raises :class:`WosplanError` when the OS refuses it (no ``CAP_SYS_NICE``)."""
    from wosplan.dispatch.priority import apply_realtime_priority, caller_scheduling_kept, request_priorities

    prio = request_priorities(rt_priority)[0]
    if prio is None:
        yield None
        return
    with caller_scheduling_kept():
        why = apply_realtime_priority(prio, "the bench's clients")
        if why is not None:
            raise WosplanError(f"--rt-priority {rt_priority}: SCHED_FIFO {prio} refused: {why}")
        yield prio


@contextlib.contextmanager
def normal_priority_here() -> Iterator[None]:
    """The calling thread at normal priority while the block runs, when it runs at ``SCHED_FIFO``
    or ``SCHED_RR`` (under :func:`realtime_clients`), so that a process started in the block begins
    at normal priority; the thread's own scheduling back afterwards."""
    get = getattr(os, "sched_getscheduler", None)
    policy = get(0) if get is not None else None
    if policy is None or policy & ~os.SCHED_RESET_ON_FORK not in (os.SCHED_FIFO, os.SCHED_RR):
        yield
        return
    from wosplan.dispatch.priority import caller_scheduling_kept

    with caller_scheduling_kept():
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        yield


@contextlib.contextmanager
def serve_child(
    args: Sequence[str],
    url: str,
    *,
    name: str = "the server",
    health: str = "/healthz",
    timeout: float = 60.0,
) -> Iterator[int]:
    """Run ``python args...`` (a server that will listen at ``url``) until ``GET url + health``
    answers 200; yields its pid. On exit: SIGINT, then kill after 10 s. The child starts at normal
    priority also under :func:`realtime_clients`, and gets SIGTERM if the calling thread ends
    first (on Linux: a bench killed from outside leaves no server behind).

    Raises :class:`WosplanError` with the tail of its stderr if it exits or times out first.
    """
    import httpx

    env = {k: v for k, v in os.environ.items() if k not in SCRUB_ENV}
    with tempfile.TemporaryFile(mode="w+b") as errlog:
        with normal_priority_here():
            proc = subprocess.Popen(
                [sys.executable, *args],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=errlog,
                env=env,
                preexec_fn=die_with_parent(signal.SIGTERM),
            )
        try:
            deadline = time.monotonic() + timeout
            while True:
                if proc.poll() is not None or time.monotonic() > deadline:
                    errlog.seek(0)
                    tail = errlog.read().decode(errors="replace")[-1500:]
                    state = f"exited with {proc.returncode}" if proc.returncode is not None else "timed out"
                    raise WosplanError(f"{name} did not start ({state}): {tail}")
                with contextlib.suppress(httpx.TransportError):
                    if httpx.get(url + health, timeout=1.0).status_code == 200:
                        break
                time.sleep(0.05)
            yield proc.pid
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(10)


@dataclass(frozen=True)
class Daemon:
    """A spawned ``wosplan serve``: its base ``url``, WebSocket ``ws_url`` and ``pid``."""

    url: str
    ws_url: str
    pid: int


@contextlib.contextmanager
def spawn_daemon(
    token: str | None = None,
    extra_args: Sequence[str] = (),
    serve: Sequence[str] = ("-m", "wosplan.cli.main", "serve"),
) -> Iterator[Daemon]:
    """``wosplan serve`` (realtime clock, the default cell) as a child process on a free loopback
    port, so clients in this process never share its GIL; stopped with SIGINT on exit. ``serve``:
    the python arguments that run ``wosplan serve`` with the options that follow them."""
    port = free_port()
    args = [*serve, "--host", "127.0.0.1", "--port", str(port),
            "--clock", "realtime", "--log-level", "warning", *extra_args]  # fmt: skip
    if token:
        args += ["--token", token]
    url = f"http://127.0.0.1:{port}"
    with serve_child(args, url, name="the daemon") as pid:
        yield Daemon(url, f"ws://127.0.0.1:{port}/v1/ws", pid)


# -- /metrics ----------------------------------------------------------------------------------------
_SAMPLE = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})?\s+(\S+)$")
_LABEL = re.compile(r'(\w+)="((?:[^"\\]|\\.)*)"')


def parse_metrics(text: str) -> list[tuple[str, dict[str, str], float]]:
    """Prometheus text -> ``[(name, labels, value)]`` (comments skipped)."""
    out = []
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        m = _SAMPLE.match(line.strip())
        if m:
            out.append((m.group(1), dict(_LABEL.findall(m.group(2) or "")), float(m.group(3))))
    return out


def dispatch_metrics(text: str) -> dict[str, dict[str, Any]]:
    """Per robot, the dispatcher figures of ``/metrics`` in the shape of ``Dispatcher.metrics()``:
    ``ticks``, ``missed_ticks``, ``lateness`` (``buckets`` [s], cumulative ``counts``),
    ``lateness_max`` (``nan``: the exposition has no max) and ``faulted``."""
    out: dict[str, dict[str, Any]] = {}
    buckets: dict[str, list[tuple[float, int]]] = {}
    for name, labels, value in parse_metrics(text):
        rid = labels.get("robot")
        if not rid:
            continue
        r = out.setdefault(rid, {"ticks": 0, "missed_ticks": 0, "lateness": {"buckets": [], "counts": []},
                                 "lateness_max": math.nan, "faulted": False})  # fmt: skip
        if name == "wosplan_tick_lateness_seconds_bucket":
            buckets.setdefault(rid, []).append((float(labels["le"]), int(value)))
        elif name == "wosplan_dispatcher_ticks_total":
            r["ticks"] = int(value)
        elif name == "wosplan_missed_ticks_total":
            r["missed_ticks"] = int(value)
        elif name == "wosplan_robot_faulted":
            r["faulted"] = bool(value)
    for rid, rows in buckets.items():
        rows.sort()
        out[rid]["lateness"] = {"buckets": [b for b, _ in rows], "counts": [c for _, c in rows]}
    return out


def lateness_delta(m0: dict[str, Any], m1: dict[str, Any], hist: Any = None) -> dict[str, Any]:
    """Tick lateness p50 / p99 / max [ms] and missed ticks between two dispatcher snapshots (the
    shape of :func:`dispatch_metrics` or ``Dispatcher.metrics()``).

    ``hist``: the histogram whose ``quantile`` interpolates the buckets (a dispatcher's own
    in-process; default one with ``m1``'s bounds and an unknown max). ``lateness_max_exact`` says
    whether max is the daemon's running max (it rose between the snapshots) or the upper bound of
    the highest bucket hit (always so from ``/metrics``; ``inf`` when that bucket is ``+Inf``).
    """
    bounds = m1["lateness"]["buckets"]
    if hist is None:
        from wosplan.dispatch.metrics import LatencyHistogram

        hist = LatencyHistogram(tuple(b for b in bounds if math.isfinite(b)))
        hist.max = math.inf
    c0 = np.diff([0, *m0["lateness"]["counts"]])
    c1 = np.diff([0, *m1["lateness"]["counts"]])
    delta = [int(x) for x in np.maximum(c1 - c0, 0)]
    exact = False
    if sum(delta) == 0:
        p50 = p99 = mx = math.nan
    else:
        p50, p99 = hist.quantile(0.5, delta), hist.quantile(0.99, delta)
        top = max(i for i, c in enumerate(delta) if c)
        max0, max1 = m0["lateness_max"], m1["lateness_max"]
        if math.isfinite(max1) and max1 > max0:
            mx, exact = max1, True
        elif math.isfinite(max1):
            mx = min(bounds[top], max1)
        else:
            mx = bounds[top]
        lo = bounds[top - 1] if top > 0 else 0.0
        # a quantile in the +Inf bucket without a known max: report that bucket's lower bound
        p50, p99 = (min(x, mx) if math.isfinite(x) else lo for x in (p50, p99))
    return {
        "ticks": int(m1["ticks"] - m0["ticks"]),
        "missed_ticks": int(m1["missed_ticks"] - m0["missed_ticks"]),
        "lateness_p50_ms": p50 * 1e3,
        "lateness_p99_ms": p99 * 1e3,
        "lateness_max_ms": mx * 1e3,
        "lateness_max_exact": exact,
    }


# -- /proc -------------------------------------------------------------------------------------------
def stat_fields(pid: int | str) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (``pid`` may be ``self/task/<tid>``);
    None if unreadable."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def proc_cpu(pid: int | str) -> float:
    """CPU seconds (utime + stime) of process ``pid`` (or a thread, ``"<pid>/task/<tid>"``); ``nan``
    if unreadable."""
    f = stat_fields(pid)
    return math.nan if f is None else (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def child_pids(pid: int) -> list[int]:
    """The child processes of ``pid`` (the realtime daemon's physics process), by scanning ``/proc``."""
    try:
        entries = [e for e in os.listdir("/proc") if e.isdigit()]
    except OSError:
        return []
    return [int(e) for e in entries if (f := stat_fields(e)) is not None and int(f[1]) == pid]


def rss_bytes(pid: int | str = "self") -> int:
    """Resident set size of a process [bytes], from ``/proc/<pid>/status`` (0 when unavailable)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0
    m = re.search(r"^VmRSS:\s+(\d+)\s+kB", text, re.MULTILINE)
    return int(m.group(1)) * 1024 if m else 0


# -- scripts -----------------------------------------------------------------------------------------
def script_main(add_parser: Callable[[Any], Any], name: str, argv: Sequence[str] | None = None) -> int:
    """Run one ``wosplan bench <name>`` sub-command as a script (``benchmarks/bench_<name>.py``)."""
    parser = argparse.ArgumentParser(prog=Path(sys.argv[0]).name or f"bench_{name}.py")
    add_parser(parser.add_subparsers(dest="bench"))
    args = parser.parse_args([name, *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))
