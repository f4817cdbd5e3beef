"""Plain ``state`` subscriptions at scale against a realtime daemon: missed dispatcher ticks.

A measurement, not a test::

    python benchmarks/bench_state_load.py [--tree DIR ...] [--clients 255] [--rate 500] [--window 5]

For each ``--tree`` (a source tree put first on the daemon's ``PYTHONPATH``; default: the one this
script imports ``wosplan`` from), in turn and ``--rounds`` times: ``wosplan serve`` (realtime, the
default cell) in a child process on a free loopback port, then windows of ``--window`` seconds:

* ``floor``: no subscriber;
* ``noread``: ``--clients`` raw WebSockets, each subscribed to plain ``state`` of every robot at
  ``--rate`` Hz, that read their subscribe reply and then nothing (small receive buffers);
* ``read``: the same clients reading (and discarding) everything, one thread for all;
* ``batch``: as ``noread`` but ``"batch": true``.

``--budget F`` serves with ``WOSPLAN_MAX_STATE_FRAMES=F`` (a tree without the budget ignores it).

``--loop-only``: no daemon, no sockets; per tree (in a child process of its own) ``--clients``
connections whose client reads the subscribe reply and nothing more, on a fake cell and the
daemon's event loop (uvloop) in one process: the loop's CPU per subscribed robot-period (no
budget), which is what a client that does not read costs once its socket is full.

Each window prints the missed ticks of all robots from ``/metrics`` (and the ticks), the daemon
process's CPU, state frames coalesced, subscriptions refused and the bytes the readers got. The
floor is measured again after every loaded window: compare a window with the floors of the same
daemon, never with another run's numbers.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import selectors
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

from wosplan.bench._common import dispatch_metrics, lateness_delta, parse_metrics, proc_cpu, spawn_daemon
from wosplan.bench.teleop_load import _HOG


def _handshake(port: int, rcvbuf: int | None) -> socket.socket:
    sock = socket.socket()
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    sock.sendall(
        f"GET /v1/ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(1)
        if not chunk:
            raise ConnectionError("closed during the handshake")
        head += chunk
    if not head.startswith(b"HTTP/1.1 101"):
        raise ConnectionError(head.split(b"\r\n", 1)[0].decode())
    return sock


def _send_text(sock: socket.socket, text: str) -> None:
    data = text.encode()
    n = len(data)
    head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack("!H", n))
    sock.sendall(head + b"\0\0\0\0" + data)  # a zero masking key leaves the payload as it is


def _read_frame(sock: socket.socket) -> bytes:
    def exact(k: int) -> bytes:
        buf = b""
        while len(buf) < k:
            chunk = sock.recv(k - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf

    _, b1 = exact(2)
    n = b1 & 0x7F
    if n == 126:
        n = struct.unpack("!H", exact(2))[0]
    elif n == 127:
        n = struct.unpack("!Q", exact(8))[0]
    return exact(n)


def _reply(sock: socket.socket) -> dict:
    """The subscribe reply (the first frame with an id; pushed frames before it are skipped)."""
    while True:
        msg = json.loads(_read_frame(sock))
        if "id" in msg:
            return msg


def _subscribe(port: int, n: int, rate: float, batch: bool, rcvbuf: int | None) -> tuple[list, int]:
    payload: dict = {"topic": "state", "rate_hz": rate}
    if batch:
        payload["batch"] = True
    socks, refused = [], 0
    for i in range(n):
        s = _handshake(port, rcvbuf)
        _send_text(s, json.dumps({"id": i, "type": "subscribe", "payload": payload}))
        s.settimeout(30)
        if not _reply(s).get("ok"):
            refused += 1
        socks.append(s)
    return socks, refused


class _Readers:
    """One thread that reads and discards everything the given sockets get."""

    def __init__(self, socks: list[socket.socket]) -> None:
        self.bytes = 0
        self._stop = threading.Event()
        self._sel = selectors.DefaultSelector()
        for s in socks:
            s.setblocking(False)
            self._sel.register(s, selectors.EVENT_READ)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(0.1):
                try:
                    data = key.fileobj.recv(1 << 16)  # type: ignore[union-attr]
                except (BlockingIOError, ConnectionError):
                    continue
                self.bytes += len(data)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sel.close()


def _snapshot(client: httpx.Client, pid: int) -> dict:
    m: dict = {"missed": 0, "ticks": 0, "coalesced": 0}
    text = client.get("/metrics", timeout=60).text
    m["robots"] = dispatch_metrics(text)
    for name, _, value in parse_metrics(text):
        if name == "wosplan_missed_ticks_total":
            m["missed"] += int(value)
        elif name == "wosplan_dispatcher_ticks_total":
            m["ticks"] += int(value)
        elif name == "wosplan_ws_state_frames_coalesced_total":
            m["coalesced"] = int(value)
    m["cpu"] = proc_cpu(pid)
    m["t"] = time.monotonic()
    return m


def _window(client: httpx.Client, pid: int, seconds: float) -> dict:
    a = _snapshot(client, pid)
    time.sleep(seconds)
    b = _snapshot(client, pid)
    dt = b["t"] - a["t"]
    late = [lateness_delta(a["robots"][r], b["robots"][r]) for r in b["robots"]]
    return {
        "late_p99_ms": max(x["lateness_p99_ms"] for x in late),
        "late_max_ms": max(x["lateness_max_ms"] for x in late),
        "missed": b["missed"] - a["missed"],
        "ticks": b["ticks"] - a["ticks"],
        "cpu": (b["cpu"] - a["cpu"]) / dt,
        "coalesced_per_s": (b["coalesced"] - a["coalesced"]) / dt,
        "seconds": dt,
    }


def _close(socks: list[socket.socket]) -> None:
    for s in socks:
        s.close()


def run_tree(tree: str | None, args: argparse.Namespace) -> list[dict]:
    if args.budget is not None:
        os.environ["WOSPLAN_MAX_STATE_FRAMES"] = str(args.budget)
    env_before, cwd = os.environ.get("PYTHONPATH"), os.getcwd()
    if tree is not None:
        os.environ["PYTHONPATH"] = tree + (os.pathsep + env_before if env_before else "")
        os.chdir(tree)  # (``python -m`` puts the working directory first on the path)
    rows = []
    try:
        extra = ("--cell", args.cell) if args.cell else ()
        with spawn_daemon(extra_args=extra) as d, httpx.Client(base_url=d.url) as client:
            port = int(d.url.rsplit(":", 1)[1])
            print(f"# daemon pid {d.pid}, wosplan from {os.readlink(f'/proc/{d.pid}/cwd')}", flush=True)
            time.sleep(args.settle)

            def floor() -> None:
                time.sleep(args.settle)
                rows.append({"tree": tree, "phase": "floor", **_window(client, d.pid, args.window)})

            floor()
            for phase in args.phases:
                batch = phase == "batch"
                reading = phase == "read"
                before = _snapshot(client, d.pid)
                socks, refused = _subscribe(port, args.clients, args.rate, batch, None if reading else 4096)
                readers = _Readers(socks) if reading else None
                time.sleep(args.settle)
                row = {
                    "tree": tree,
                    "phase": phase,
                    "refused": refused,
                    **_window(client, d.pid, args.window),
                }
                if readers is not None:
                    row["read_MB_per_s"] = readers.bytes / 1e6 / (args.settle + row["seconds"])
                    readers.stop()
                _close(socks)
                time.sleep(args.settle)
                row["missed_all"] = _snapshot(client, d.pid)["missed"] - before["missed"]
                rows.append(row)
                floor()
    finally:
        os.chdir(cwd)
        if tree is not None:
            if env_before is None:
                os.environ.pop("PYTHONPATH", None)
            else:
                os.environ["PYTHONPATH"] = env_before
    return rows


def _fmt(row: dict) -> str:
    extra = ""
    if "refused" in row:
        extra += f" refused={row['refused']}"
    if "missed_all" in row:
        extra += f" missed(setup..close)={row['missed_all']}"
    if "read_MB_per_s" in row:
        extra += f" read={row['read_MB_per_s']:.2f}MB/s"
    tree = Path(row["tree"]).name if row["tree"] else "-"
    late = f"{row['late_p99_ms']:5.2f}/{row['late_max_ms']:5.1f}ms"
    return (
        f"{tree:>10} {row['phase']:>7}: missed={row['missed']:5d} ticks={row['ticks']:5d} "
        f"late p99/max={late} cpu={row['cpu'] * 100:5.1f}% coalesced/s={row['coalesced_per_s']:8.0f}{extra}"
    )


def _loop_child(args: argparse.Namespace) -> None:
    """``--loop-only``'s child: the event loop's CPU for stuck subscribers, in this process."""
    import inspect

    import uvloop
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "server"))
    from server_util import FakeCell, ScriptedSocket  # (the tests' fake cell and socket)

    from wosplan.runtime.heap import freeze_startup_heap
    from wosplan.server.daemon import Daemon
    from wosplan.server.ws import Connection

    async def go() -> None:
        kw = {"max_state_frames": 1e12} if "max_state_frames" in inspect.signature(Daemon).parameters else {}
        cell = FakeCell(("fr3", "lite6", "ur5"))
        daemon = Daemon(cell, token=None, max_body_bytes=10_000, max_rate_hz=500, **kw)  # type: ignore[arg-type]
        payload = {
            "topic": "state",
            "rate_hz": args.rate,
            **({"batch": True} if args.phases == ["batch"] else {}),
        }
        frame = json.dumps({"id": 1, "type": "subscribe", "payload": payload})
        socks = [ScriptedSocket([frame], reads=1) for _ in range(args.clients)]
        tasks = [asyncio.create_task(Connection(sock, daemon).run()) for sock in socks]  # type: ignore[arg-type]
        await asyncio.sleep(args.settle)
        c0, t0, w0 = daemon.counters.ws_state_coalesced, time.process_time(), time.perf_counter()
        built0 = sum(r.n for r in daemon.cell.robots.values())
        await asyncio.sleep(args.window)
        c1, t1, w1 = daemon.counters.ws_state_coalesced, time.process_time(), time.perf_counter()
        built = sum(r.n for r in daemon.cell.robots.values()) - built0
        asked = args.clients * args.rate * (1 if args.phases == ["batch"] else 3)
        print(
            f"{Path.cwd().name:>10} {args.phases[0]:>7}: {args.clients} stuck clients, {asked:.0f} frames/s "
            "asked: "
            f"loop cpu={100 * (t1 - t0) / (w1 - w0):5.1f}% coalesced/s={(c1 - c0) / (w1 - w0):8.0f} "
            f"us/coalesced={1e6 * (t1 - t0) / max(c1 - c0, 1):5.2f} snapshots/s={built / (w1 - w0):6.0f}",
            flush=True,
        )
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        daemon.close()

    freeze_startup_heap()
    uvloop.run(go())


def _loop_only(args: argparse.Namespace, trees: list) -> None:
    for _ in range(args.rounds):
        for tree in trees:
            for phase in args.phases:
                cmd = [sys.executable, str(Path(__file__).resolve()), "--loop-child", "--phases", phase]
                cmd += ["--clients", str(args.clients), "--rate", str(args.rate)]
                cmd += ["--window", str(args.window), "--settle", str(args.settle)]
                env = dict(os.environ, PYTHONPATH=tree) if tree else None
                subprocess.run(cmd, cwd=tree, env=env, check=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tree", action="append", default=None, help="source tree for the daemon (repeatable)")
    p.add_argument("--clients", type=int, default=255)
    p.add_argument("--rate", type=float, default=500.0)
    p.add_argument("--window", type=float, default=5.0)
    p.add_argument("--settle", type=float, default=1.0)
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--phases", nargs="+", default=["noread", "read"], choices=["noread", "read", "batch"])
    p.add_argument("--cell", default=None, help="the daemon's cell file (default: the default cell)")
    p.add_argument("--budget", type=float, default=None, help="WOSPLAN_MAX_STATE_FRAMES for the daemon")
    p.add_argument("--hogs", type=int, default=0, help="CPU hog processes beside the daemon, all phases")
    p.add_argument("--busy-ms", type=float, default=30.0, help="each hog's busy time of every 50 ms")
    p.add_argument("--loop-only", action="store_true", help="only the event loop, in-process, stuck clients")
    p.add_argument("--loop-child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    trees = args.tree or [None]
    if args.loop_child:
        _loop_child(args)
        return 0
    if args.loop_only:
        _loop_only(args, trees)
        return 0
    out = []
    hog = [sys.executable, "-c", _HOG, str(args.busy_ms), "50"]
    hogs = [subprocess.Popen(hog) for _ in range(args.hogs)]
    try:
        _rounds(args, trees, out)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    if args.json:
        print(json.dumps(out))
    return 0


def _rounds(args: argparse.Namespace, trees: list, out: list) -> None:
    for _ in range(args.rounds):
        for tree in trees:
            for row in run_tree(tree, args):
                out.append(row)
                print(_fmt(row), flush=True)


if __name__ == "__main__":
    sys.exit(main())
