"""What an open dashboard costs the daemon: bytes per second per page, daemon CPU with 0, 1, 5 pages.

Run: ``python benchmarks/bench_dashboard.py [--seconds 10] [--pages 0,1,5] [--rate HZ]``
or ``python benchmarks/bench_dashboard.py --teleop [--pages 0,1,0,1] [--seconds 5] [--rt-priority N]
[--nice N|idle] [--listeners]``

A real ``wosplan serve`` (realtime clock, its physics process included) and headless Debian
chromium pages (``/usr/bin/chromium`` with the flags of tests/ui: WebGL on SwiftShader, compositing
in software, as on a machine without a GPU; no automation attached, see :class:`Viewer`). For each
page count the pages are opened and loaded (models included), then the daemon's CPU time (its process and its
children), chromium's (every process of it) and the bytes every page received (WebSocket frames
and HTTP bodies, as the page counts them in ``window.wosplanDashboard.stats()``) are measured over
the same ``--seconds``. The floor is the daemon with no page open, measured in the same run; CPU is
printed as a share of one core and as a ratio to that floor.

``--teleop`` instead runs the FR3 teleop stream of ``wosplan bench teleop`` with each page count
open and prints its figures beside the bare echo floor of the same run (before any page opens,
and in each row with its pages open), with the daemon's and chromium's CPU and the load average per
row; ``--rt-priority N`` runs the daemon with it and the stream's client and the echo server at its
event loop's SCHED_FIFO priority (chromium at normal priority); ``--nice N`` runs chromium at
nice N, ``--nice idle`` at ``SCHED_IDLE`` (roughly a viewer on another machine); ``--listeners``
opens, instead of pages, processes subscribed as a page is that draw nothing (the page's traffic
without chromium). A page count may carry the page's query (``--pages '0,1,1?fps3d=0.01'``), to
compare page settings in alternating rows of one run; a second table splits chromium's CPU of each
row by process and thread (:data:`SPLIT`). Needs chromium.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from wosplan.bench._common import (
    child_pids,
    dispatch_metrics,
    normal_priority_here,
    proc_cpu,
    realtime_clients,
    spawn_daemon,
    stat_fields,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "ui"))
from ui_util import CHROMIUM, FLAGS  # the browser tests' chromium and flags


def cpu_seconds(pid: int) -> tuple[float, float]:
    """CPU [s] (utime + stime) of the daemon with its children (the physics process), and of its
    main thread alone: the event loop, where serving pages costs (a process gone counts 0)."""
    total = sum(c for p in (pid, *child_pids(pid)) if not math.isnan(c := proc_cpu(p)))
    loop = proc_cpu(f"{pid}/task/{pid}")
    return total, 0.0 if math.isnan(loop) else loop


def descendants(root: int) -> set[int]:
    """Every process below ``root`` (children, their children, ...), from ``/proc``."""
    parent: dict[int, int] = {}
    for e in os.listdir("/proc"):
        if e.isdigit() and (f := stat_fields(e)) is not None:
            parent[int(e)] = int(f[1])
    out: set[int] = set()
    frontier = {root}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier} - out
        out |= frontier
    return out


def browser_pids(daemon_pid: int) -> set[int]:
    """The chromium processes this script started (browser, zygotes, renderers, GPU process)."""
    mine = descendants(os.getpid()) - descendants(daemon_pid) - {daemon_pid}
    out = set()
    for p in mine:
        try:
            if "chrom" in os.readlink(f"/proc/{p}/exe"):
                out.add(p)
        except OSError:
            pass
    return out


def browser_cpu(pids: set[int]) -> dict[int, float]:
    return {p: c for p in pids if not math.isnan(c := proc_cpu(p))}


# Where chromium's CPU goes, by process and thread (None: any): the GPU process runs WebGL on its
# main thread and SwiftShader's workers and, compositing in software, draws each page frame on its
# VizCompositorThread; a renderer runs the page's script, style, layout and paint on its main
# thread, and composites and rasters on others.
SPLIT = (("GPU main", "gpu-process", "main"), ("GPU viz", "gpu-process", "VizCompositor"),
         ("GPU rest", "gpu-process", None), ("rend. main", "renderer", "main"),
         ("rend. rest", "renderer", None), ("other", None, None))  # fmt: skip


def process_type(pid: int) -> str | None:
    """Chromium's ``--type=`` of a process (``gpu-process``, ``renderer``, ...); "" for the browser
    process itself; None if it is gone. Chromium rewrites its command line space-separated."""
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").split()
    except OSError:
        return None
    return next((a.split("=", 1)[1] for a in args if a.startswith("--type=")), "")


def thread_cpu(pids: set[int]) -> dict[tuple[int, int], tuple[str, str, float]]:
    """Per (process, thread) of ``pids``: the process type, the thread's name (truncated to 15
    characters by the kernel) and its CPU [s]."""
    out = {}
    for p in pids:
        kind = process_type(p)
        try:
            tids = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tids:
            try:  # the main thread's name is the process's: "main" instead
                name = "main" if int(t) == p else Path(f"/proc/{p}/task/{t}/comm").read_text().strip()
            except OSError:
                continue
            if kind is not None and not math.isnan(c := proc_cpu(f"{p}/task/{t}")):
                out[(p, int(t))] = (kind, name, c)
    return out


def cpu_split(before: dict, after: dict, dt: float) -> dict[str, float]:
    """:data:`SPLIT`'s shares of one core over ``dt`` [s], from two :func:`thread_cpu` looks."""
    out = dict.fromkeys((name for name, _, _ in SPLIT), 0.0)
    for key, (kind, thread, c) in after.items():
        if key in before:
            name = next(n for n, k, t in SPLIT if k in (kind, None) and (t is None or thread.startswith(t)))
            out[name] += (c - before[key][2]) / dt
    return out


def cpu_share(before: dict[int, float], after: dict[int, float], dt: float) -> float:
    """CPU of the processes alive at both ends over ``dt`` [s], as a share of one core."""
    return sum(after[p] - before[p] for p in after if p in before) / dt


def dispatch_figures(url: str) -> dict[str, dict]:
    return dispatch_metrics(httpx.get(url + "/metrics", timeout=10).text)


def p99_lateness(before: dict, after: dict) -> float:
    """Worst robot's bucket bound [s] holding 99 % of the ticks between two /metrics snapshots."""
    worst = 0.0
    for rid, a in after.items():
        if rid not in before:
            continue
        prev = dict(zip(before[rid]["lateness"]["buckets"], before[rid]["lateness"]["counts"], strict=True))
        rows = sorted(
            (le, n - prev.get(le, 0))
            for le, n in zip(a["lateness"]["buckets"], a["lateness"]["counts"], strict=True)
        )
        total = rows[-1][1] if rows else 0
        if total > 0:
            worst = max(worst, next((le for le, n in rows if n >= 0.99 * total), math.inf))
    return worst


def page_counts(pages: list[Any]) -> list[tuple[float, float, float, float]]:
    """Per page: (WebSocket bytes, WebSocket frames, HTTP body bytes) received so far, and the page's
    own clock [s] (reading five pages one after the other takes a while on a loaded machine)."""
    return [p.stats() for p in pages]


def per_page_rate(before: list[tuple[float, ...]], after: list[tuple[float, ...]], k: int) -> float:
    """Mean over the pages of count ``k`` of :func:`page_counts` per second, each page over its
    own clock's interval; 0 without pages."""
    rates = [(y[k] - x[k]) / (y[3] - x[3]) for x, y in zip(before, after, strict=True)]
    return sum(rates) / len(rates) if rates else 0.0


def measure(url: str, pid: int, pages: list[Any], seconds: float) -> dict[str, float]:
    b0, m0 = page_counts(pages), dispatch_figures(url)
    pids = browser_pids(pid)
    (c0, l0), t0, r0 = cpu_seconds(pid), time.monotonic(), browser_cpu(pids)
    time.sleep(seconds)
    (c1, l1), t1, r1 = cpu_seconds(pid), time.monotonic(), browser_cpu(pids)
    b1, m1 = page_counts(pages), dispatch_figures(url)
    dt = t1 - t0

    robots = [r for r in m1 if r in m0]
    return {
        "cpu": (c1 - c0) / dt, "loop_cpu": (l1 - l0) / dt, "browser_cpu": cpu_share(r0, r1, dt),
        "ws_bytes": per_page_rate(b0, b1, 0), "ws_frames": per_page_rate(b0, b1, 1),
        "http_bytes": per_page_rate(b0, b1, 2),
        "ticks": sum(m1[r]["ticks"] - m0[r]["ticks"] for r in robots),
        "missed": sum(m1[r]["missed_ticks"] - m0[r]["missed_ticks"] for r in robots),
        "p99": p99_lateness(m0, m1),
    }  # fmt: skip


def devtools(ws_url: str, method: str, params: dict[str, Any]) -> dict[str, Any]:
    """One DevTools command over a connection of its own; its result."""
    from websockets.sync.client import connect

    with connect(ws_url, max_size=None, open_timeout=30) as ws:
        ws.send(json.dumps({"id": 1, "method": method, "params": params}))
        while (msg := json.loads(ws.recv(timeout=60))).get("id") != 1:
            pass
    if "error" in msg:
        raise RuntimeError(f"{method}: {msg['error']}")
    return msg["result"]


class Page:
    """One tab of :class:`Viewer`, read through a DevTools connection opened per look."""

    def __init__(self, viewer: Viewer, target: dict[str, Any]) -> None:
        self.viewer, self.id, self.ws_url = viewer, target["id"], target["webSocketDebuggerUrl"]
        self.query = ""

    def evaluate(self, expression: str) -> Any:
        res = devtools(self.ws_url, "Runtime.evaluate", {"expression": expression, "returnByValue": True})
        if "exceptionDetails" in res:
            raise RuntimeError(f"{expression}: {res['exceptionDetails']}")
        return res["result"].get("value")

    def stats(self) -> tuple[float, float, float, float]:
        js = "(s => [s.wsBytes, s.wsFrames, s.httpBytes, s.seconds])(window.wosplanDashboard.stats())"
        return tuple(float(v) for v in self.evaluate(js))  # type: ignore[return-value]

    def wait_for(self, expression: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while not self.evaluate(f"!!({expression})"):
            if time.monotonic() > end:
                raise TimeoutError(f"{expression} still false after {timeout:g} s")
            time.sleep(0.5)

    def close(self) -> None:
        httpx.get(f"{self.viewer.http}/json/close/{self.id}", timeout=30)


def _lower_priority(nice: int | str) -> Any:
    if nice == "idle":
        return lambda: os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    return lambda: os.nice(int(nice))


class Viewer:
    """Headless Debian chromium with the browser tests' flags, and no automation attached: tabs
    are opened through its DevTools HTTP endpoint and read by a short DevTools connection per look,
    so between looks a page runs as in anyone's browser. (Playwright's driver, attached, received
    every WebSocket frame of the page as well: about 4 % of a core more, in its own process.)
    ``nice``: the niceness of every chromium process, or ``"idle"``: ``SCHED_IDLE`` (it runs only
    on a CPU nothing else wants)."""

    def __init__(self, nice: int | str = 0) -> None:
        self.dir = tempfile.mkdtemp(prefix="wosplan-chromium-")
        args = [CHROMIUM, "--headless", *FLAGS, "--remote-debugging-port=0", f"--user-data-dir={self.dir}",
                "--window-size=1280,800", "about:blank"]  # fmt: skip
        with normal_priority_here():  # (under --rt-priority this thread runs at SCHED_FIFO)
            self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                         preexec_fn=_lower_priority(nice) if nice else None)  # fmt: skip
        port_file, end = Path(self.dir) / "DevToolsActivePort", time.monotonic() + 60
        while not (port_file.exists() and port_file.read_text().strip()):
            if self.proc.poll() is not None or time.monotonic() > end:
                self.close()
                raise RuntimeError(f"{CHROMIUM} did not start (exit code {self.proc.returncode})")
            time.sleep(0.1)
        self.http = f"http://127.0.0.1:{port_file.read_text().split()[0]}"

    def new_page(self, url: str) -> Page:
        """A tab in a window of its own: a headless tab behind another one is hidden (and the
        page then draws nothing and takes the state at 1 Hz)."""
        browser = httpx.get(f"{self.http}/json/version", timeout=30).json()["webSocketDebuggerUrl"]
        tid = devtools(browser, "Target.createTarget", {"url": url, "newWindow": True})["targetId"]
        targets = httpx.get(f"{self.http}/json/list", timeout=30).json()
        return Page(self, next(t for t in targets if t["id"] == tid))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.dir, ignore_errors=True)


_LISTENER = r"""
import json, pathlib, sys, time
from websockets.sync.client import connect
url, rate, out = sys.argv[1], float(sys.argv[2]), pathlib.Path(sys.argv[3])
with connect(url, max_size=None) as ws:
    for i, (topic, extra) in enumerate((("state", {"rate_hz": rate}), ("motion", {}))):
        ws.send(json.dumps({"id": i, "type": "subscribe", "payload": {"topic": topic, **extra}}))
    n = size = 0
    t0 = last = time.monotonic()
    while True:
        size += len(ws.recv())
        n += 1
        if (now := time.monotonic()) - last > 0.2:
            tmp = out.with_suffix(".tmp")
            tmp.write_text(f"{size} {n} 0 {now - t0}")
            tmp.replace(out)  # whole: the reader never sees a half-written file
            last = now
"""


class Listener:
    """A page's WebSocket traffic without the page: a process subscribed as the dashboard is (state
    at ``rate`` Hz, motion) that reads every frame and draws nothing (``--listeners``; their own
    CPU is not counted, and ``--nice`` does not apply to them)."""

    def __init__(self, ws_url: str, rate: float) -> None:
        fd, name = tempfile.mkstemp(prefix="wosplan-listener-")
        os.close(fd)
        self.file = Path(name)
        with normal_priority_here():
            self.proc = subprocess.Popen([sys.executable, "-c", _LISTENER, ws_url, str(rate), name])
        end = time.monotonic() + 30
        while not self.file.read_text():
            if self.proc.poll() is not None or time.monotonic() > end:
                self.close()
                raise RuntimeError("the listener did not connect")
            time.sleep(0.1)

    def stats(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.file.read_text().split())  # type: ignore[return-value]

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)
        self.file.unlink(missing_ok=True)
        self.file.with_suffix(".tmp").unlink(missing_ok=True)


def open_pages(viewer: Viewer, url: str, pages: list[Page], n: int, query: str = "") -> None:
    """Close or open dashboard pages until ``n`` are open at ``/ui/{query}``, each with its 3D
    scene loaded (pages open at another query are closed first)."""
    while pages and (len(pages) > n or pages[-1].query != query):
        pages.pop().close()
    while len(pages) < n:
        p = viewer.new_page(f"{url}/ui/{query}")
        p.wait_for("window.wosplanDashboard && window.wosplanDashboard.sceneReady", timeout=120)
        p.query = query
        pages.append(p)
    hidden = [i for i, p in enumerate(pages) if p.evaluate("document.visibilityState") != "visible"]
    if hidden:
        raise RuntimeError(f"pages {hidden} are hidden: they would not draw")


def page_rows(spec: str, rate: float | None = None) -> list[tuple[int, str]]:
    """``--pages``: comma-separated page counts, each optionally with the page's own query, as in
    ``0,1,1?fps3d=0.5`` (A/B of page settings in one run); ``rate``: ``?rate=`` on every page."""
    rows = []
    for item in spec.split(","):
        n, _, q = item.partition("?")
        args = [a for a in (f"rate={rate:g}" if rate else "", q) if a]
        rows.append((int(n), "?" + "&".join(args) if args else ""))
    return rows


def row_label(n: int, query: str) -> str:
    return f"{n}{query if n else ''}"


def teleop_with_pages(
    counts: list[tuple[int, str]],
    seconds: float,
    nice: int | str = 0,
    listeners: float | None = None,
    rt_priority: int | None = None,
) -> int:
    """The teleop stream of ``wosplan bench teleop`` (grid timing, 25 Hz, duration form) with 0, 1,
    ... pages open on the same daemon, beside the bare FastAPI/uvicorn echo of the same run; per
    row the CPU of the daemon (with its physics process) and of every chromium process over the
    stream, and the load average after it. ``listeners``: instead of pages, :class:`Listener`
    processes with the state topic at this rate [Hz]. ``rt_priority``: the daemon at
    ``--rt-priority``, the clients and the echo server at its event loop's priority, as ``wosplan
    bench teleop --rt-priority`` (the browser and the listeners at normal priority)."""
    with realtime_clients(rt_priority) as prio:
        return _teleop_with_pages(counts, seconds, nice, listeners, (rt_priority, prio))


def _teleop_with_pages(
    counts: list[tuple[int, str]], seconds: float, nice: int | str, listeners: float | None,
    rt: tuple[int | None, int | None],
) -> int:  # fmt: skip
    from wosplan.bench import echo
    from wosplan.bench.teleop import realtime_stream
    from wosplan.config import load_cell
    from wosplan.kinematics.model import RobotModel

    model = RobotModel(load_cell().robot("fr3"))
    echo_s = min(seconds, 3.0)
    floor = echo.run(echo_s, 25.0, rt[1])["ws"]["p50_ms"]
    rows = []
    with spawn_daemon(extra_args=() if rt[0] is None else ("--rt-priority", str(rt[0]))) as daemon:
        browser = Viewer(nice) if listeners is None else None
        pages: list[Any] = []
        try:
            realtime_stream(daemon, 25.0, "durations", 0.6, model)  # warm-up
            for i, (n, query) in enumerate(counts):
                if browser is not None:
                    open_pages(browser, daemon.url, pages, n, query)
                while len(pages) > n:
                    pages.pop().close()
                while len(pages) < n:
                    pages.append(Listener(daemon.ws_url, listeners))
                time.sleep(2.0)
                pids, w0 = browser_pids(daemon.pid), page_counts(pages)
                s0, b0 = thread_cpu(pids), browser_cpu(pids)
                (d0, l0), t0 = cpu_seconds(daemon.pid), time.monotonic()
                figs = realtime_stream(daemon, 25.0, "durations", seconds, model, i + 1)
                (d1, l1), t1 = cpu_seconds(daemon.pid), time.monotonic()
                b1, s1 = browser_cpu(pids), thread_cpu(pids)
                w1 = page_counts(pages)
                # the floor under the same load (the pages slow every process, the echo's too),
                # after the stream's readings
                figs["echo_p50"] = echo.run(echo_s, 25.0, rt[1])["ws"]["p50_ms"]
                figs["split"] = cpu_split(s0, s1, t1 - t0)
                figs["ws_frames"] = per_page_rate(w0, w1, 1)
                figs["ws_bytes"] = per_page_rate(w0, w1, 0)
                figs["browser_cpu"] = cpu_share(b0, b1, t1 - t0)
                figs["daemon_cpu"] = (d1 - d0) / (t1 - t0)
                figs["loop_cpu"] = (l1 - l0) / (t1 - t0)
                figs["load"] = os.getloadavg()[0]
                rows.append((row_label(n, query), figs))
        finally:
            for p in pages if browser is None else []:
                p.close()
            if browser is not None:
                browser.close()
    prio = f", chromium at nice {nice}" if nice else ", chromium at the daemon's priority"
    if nice == "idle":
        prio = ", chromium at SCHED_IDLE"
    if listeners is not None:
        prio = f": listener processes instead (state {listeners:g} Hz + motion, no drawing)"
    if rt[0] is not None:
        clients = "normal priority" if rt[1] is None else f"SCHED_FIFO {rt[1]}"
        prio += f"; daemon at --rt-priority {rt[0]}, the stream's client and the echo server at {clients}"
    print(f"\nFR3 teleop stream (25 Hz, 5 x 0.04 s, grid timing) with dashboard pages open{prio}; "
          f"bare echo p50 {floor:.2f} ms in the same run before any page opened, and in each row "
          f"with its pages open (x row echo: the reply's p50 and p99 over that echo's p50); "
          f"{os.cpu_count()} cores; CPU over each stream (its homing move included) in % of one "
          f"core")  # fmt: skip
    w = max(5, *(len(n) for n, _ in rows))
    print(f"{'pages':>{w}}  {'reply p50 [ms]':>14}  {'x echo':>6}  {'row echo p50':>12}  "
          f"{'x row echo':>10}  {'reply p99 [ms]':>14}  {'x row echo':>10}  "
          f"{'plan p50 [ms]':>13}  {'stretched':>9}  {'lag [ms]':>8}  {'daemon CPU':>10}  "
          f"{'event loop':>10}  {'chromium CPU':>12}  {'WS frames/s a page':>18}  {'WS kB/s a page':>14}  "
          f"{'load 1 min':>10}")  # fmt: skip
    for n, f in rows:
        r = f["reply"]
        cpu = (f"{100 * f['daemon_cpu']:>9.0f}%  {100 * f['loop_cpu']:>9.0f}%  "
               f"{100 * f['browser_cpu']:>11.1f}%  {f['ws_frames']:>18.1f}  "
               f"{f['ws_bytes'] / 1e3:>14.1f}")  # fmt: skip
        e = f["echo_p50"]
        print(f"{n:>{w}}  {r['p50_ms']:>14.2f}  {r['p50_ms'] / floor:>6.2f}  {e:>9.2f} ms  "
              f"{r['p50_ms'] / e:>10.2f}  {r['p99_ms']:>14.2f}  {r['p99_ms'] / e:>10.2f}  "
              f"{f['plan_p50_ms']:>13.2f}  {f['stretched']:>9}  {f['lag_ms']:>8.0f}  {cpu}  "
              f"{f['load']:>10.2f}")  # fmt: skip
    print_split(rows, w)
    return 0


def print_split(rows: list[tuple[str, dict[str, Any]]], w: int) -> None:
    """Chromium's CPU of each row, by process and thread (:data:`SPLIT`)."""
    print("\nchromium by process and thread, % of one core: GPU process main thread (WebGL "
          "commands), its compositor (the page's frames, drawn in software) and the rest "
          "(SwiftShader's workers, ...); the renderers' main threads (script, style, layout, paint) "
          "and the rest (compositor, raster); other processes (browser, network)")  # fmt: skip
    print(f"{'pages':>{w}}  " + "  ".join(f"{name:>10}" for name, _, _ in SPLIT))
    for n, f in rows:
        print(f"{n:>{w}}  " + "  ".join(f"{100 * f['split'][name]:>9.1f}%" for name, _, _ in SPLIT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_dashboard.py", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measurement per page count [s]")
    ap.add_argument("--pages", default="0,1,5",
                    help="page counts, comma-separated (default 0,1,5); a count may carry its pages' "
                    "query, as in 0,1,1?fps3d=0.5,0,1 (page settings A/B in one run)")  # fmt: skip
    ap.add_argument("--rate", type=float, help="state topic rate of each page [Hz] (default: the page's own)")
    ap.add_argument("--teleop", action="store_true",
                    help="instead: the FR3 25 Hz teleop stream's figures with each page count open, "
                    "beside the bare echo floor of the same run")  # fmt: skip
    ap.add_argument("--nice", type=lambda v: v if v == "idle" else int(v), default=0,
                    help="with --teleop: run chromium at this nice value, or 'idle' for SCHED_IDLE "
                    "(a viewer on another machine, roughly); default 0, the daemon's own "
                    "priority")  # fmt: skip
    ap.add_argument("--rt-priority", type=int, metavar="N",
                    help="with --teleop: the daemon at --rt-priority N, the stream's client and the "
                    "echo server at its event loop's SCHED_FIFO priority (N - 2), chromium at "
                    "normal priority (needs CAP_SYS_NICE)")  # fmt: skip
    ap.add_argument("--listeners", action="store_true",
                    help="with --teleop: each page is a process subscribed as the page is (state "
                    "topic at --rate or 10 Hz, motion) that draws nothing: the page's traffic "
                    "without chromium")  # fmt: skip
    args = ap.parse_args(argv)
    counts = page_rows(args.pages, args.rate)
    if args.teleop:
        listeners = (args.rate or 10.0) if args.listeners else None
        return teleop_with_pages(counts, args.seconds, args.nice, listeners, args.rt_priority)
    rows = []
    with spawn_daemon() as daemon:
        url, pid = daemon.url, daemon.pid
        browser = Viewer()
        try:
            pages: list[Page] = []
            rate = None
            for n, query in counts:
                open_pages(browser, url, pages, n, query)
                if pages:
                    rate = pages[0].evaluate("window.wosplanDashboard.stateRate")
                time.sleep(2.0)  # past the page loads (models, first /trace) before measuring
                m = measure(url, pid, pages, args.seconds)
                rows.append((n, m))
                print(f"  {n} page(s): daemon CPU {100 * m['cpu']:.1f} % of a core, event loop "
                      f"{100 * m['loop_cpu']:.1f} %, chromium {100 * m['browser_cpu']:.1f} %",
                      flush=True)  # fmt: skip
        finally:
            browser.close()
    floor = next((m["cpu"] for n, m in rows if n == 0), None)
    hz = rate or args.rate or "the page's default"
    print(f"\ndashboard cost (realtime daemon, default cell, state topic at {hz} Hz per "
          f"page, {args.seconds:g} s per row, load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores)")
    loop_floor = next((m["loop_cpu"] for n, m in rows if n == 0), None)
    print(f"{'pages':>5}  {'daemon CPU [% core]':>19}  {'vs 0':>5}  "
          f"{'event loop [% core]':>19}  {'vs 0':>5}  "
          f"{'ticks':>5}  {'missed':>6}  {'p99 late ≤':>10}  "
          f"{'chromium [% core]':>17}  "
          f"{'per page [kB/s]':>15}  {'WS frames/s':>11}  {'WS kB/s':>7}  {'HTTP kB/s':>9}")  # fmt: skip
    for n, m in rows:
        ratio = f"{m['cpu'] / floor:.2f}x" if floor else "-"
        loop_ratio = f"{m['loop_cpu'] / loop_floor:.2f}x" if loop_floor else "-"
        disp = f"{m['ticks']:>5.0f}  {m['missed']:>6.0f}  {1e3 * m['p99']:>7.2f} ms"
        if n:
            total = (m["ws_bytes"] + m["http_bytes"]) / 1e3
            ws, http = m["ws_bytes"] / 1e3, m["http_bytes"] / 1e3
            per = f"{total:>15.1f}  {m['ws_frames']:>11.1f}  {ws:>7.1f}  {http:>9.1f}"
        else:
            per = f"{'-':>15}"
        print(f"{n:>5}  {100 * m['cpu']:>19.1f}  {ratio:>5}  {100 * m['loop_cpu']:>19.1f}  {loop_ratio:>5}  "
              f"{disp}  {100 * m['browser_cpu']:>17.1f}  {per}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
