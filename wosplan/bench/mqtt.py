"""``wosplan bench mqtt``: the MQTT bridge through a real broker, beside the WebSocket, in one run.

The daemon runs as a child process (``wosplan serve``, the default cell, realtime, bridged to
``--broker`` with ``--mqtt-state-hz``); this process is the client. Each scenario runs
``--seconds``:

1. ``echo_mqtt`` (the floor): a bare paho echo in a child process of its own subscribes to a
   topic and publishes each message back, QoS 1 both ways, through the same broker. The request
   is the teleop request's bytes, at the teleop rate;
2. ``teleop_ws``: fr3 at 25 Hz, each request the last 5 samples (0.04 s apart) of a moving
   Cartesian target (a circle of 5 cm in y-z, 8 s a lap), ``tail``, over ``/v1/ws``;
3. ``teleop_mqtt``: the same stream through the broker (``wos/<daemon>/fr3/request``, QoS 1,
   replies on a reply topic);
4. ``fanout``: ``--subscribers`` clients (10) subscribe to fr3's state topic for ``--seconds``.
   Reported: messages per second per subscriber against the set rate, and the spread of one
   state message's arrival across the subscribers. Also the message's age on arrival: arrival
   time minus the state's ``time``, mapped to the client's clock through ``/v1/clock``. The age
   includes up to one dispatcher period, since ``time`` is the last tick.

Latency is send to reply on the client's ``perf_counter`` [ms]. The ratios divide by the echo's
figure of the same run. Without ``--broker``, a Debian ``mosquitto`` is started on a free
loopback port for the run and stopped by its pid.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from wosplan.bench._common import format_summary, free_port, spawn_daemon, summarize, summary_header
from wosplan.errors import WosplanError

__all__ = ["add_parser", "run", "run_cli"]

#: Teleop stream (as ``bench e2e``'s): waypoints, spacing [s], rate [Hz].
TELEOP_N, TELEOP_D, TELEOP_HZ = 5, 0.04, 25.0


def _wait(cond: Any, what: str, timeout: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise WosplanError(f"timed out waiting for {what}")
        time.sleep(0.01)


@contextlib.contextmanager
def _own_broker() -> Iterator[str]:
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    if not os.access(exe, os.X_OK):
        raise WosplanError("no --broker given and mosquitto is not installed (apt-get install mosquitto)")
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        conf = os.path.join(tmp, "mosquitto.conf")
        with open(conf, "w") as f:
            f.write(
                f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\nlog_type error\n"
                "set_tcp_nodelay true\n"
            )
        proc = subprocess.Popen([exe, "-c", conf], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            _wait(lambda: _listening(port) or proc.poll() is not None, "mosquitto to listen")
            if proc.poll() is not None:
                raise WosplanError(f"mosquitto exited with {proc.returncode}")
            yield f"mqtt://127.0.0.1:{port}"
        finally:
            proc.terminate()
            proc.wait(10)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


class _Mqtt:
    """A paho MQTT 5 client whose messages on subscribed topics land in per-topic lists."""

    def __init__(self, broker: str, name: str) -> None:
        import paho.mqtt.client as paho
        from paho.mqtt.enums import CallbackAPIVersion

        parts = urlsplit(broker)
        self.cond = threading.Condition()
        self.got: dict[str, list[tuple[float, bytes]]] = {}
        self.c = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"{name}-{uuid.uuid4().hex[:6]}",
                             protocol=paho.MQTTv5)  # fmt: skip
        if parts.username:
            self.c.username_pw_set(parts.username, parts.password)
        if parts.scheme == "mqtts":
            self.c.tls_set()
        self.c.on_message = self._on_message
        self.c.on_socket_open = _no_delay
        self.c.connect(
            parts.hostname or "127.0.0.1", parts.port or (8883 if parts.scheme == "mqtts" else 1883)
        )
        self.c.loop_start()

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        t = time.perf_counter()
        with self.cond:
            self.got.setdefault(msg.topic, []).append((t, bytes(msg.payload)))
            self.cond.notify_all()

    def subscribe(self, topic: str) -> None:
        self.got.setdefault(topic, [])
        self.c.subscribe(topic, qos=1)

    def take(self, topic: str, timeout: float = 30.0) -> tuple[float, bytes]:
        with self.cond:
            if not self.cond.wait_for(lambda: bool(self.got.get(topic)), timeout):
                raise WosplanError(f"no message on {topic} within {timeout:g} s")
            return self.got[topic].pop(0)

    def close(self) -> None:
        self.c.disconnect()
        self.c.loop_stop()


def _no_delay(client: Any, userdata: Any, sock: Any) -> None:
    with contextlib.suppress(OSError, AttributeError):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def _echo_main(broker: str, topic: str) -> None:
    """The bare echo (a child process): every message on ``topic/req`` back on ``topic/rep``."""
    client = _Mqtt(broker, "echo")
    client.c.on_message = lambda c, u, m: c.publish(f"{topic}/rep", m.payload, qos=1)
    client.c.subscribe(f"{topic}/req", qos=1)
    client.c.publish(f"{topic}/ready", b"1", qos=1)
    with contextlib.suppress(KeyboardInterrupt):
        while True:
            time.sleep(3600)
    client.close()


def _circle(home: list[float], t: float) -> list[float]:
    w = 2 * math.pi * t / 8.0
    p = list(home)
    p[0] += 0.01 * math.sin(2 * w)
    p[1] += 0.05 * math.sin(w)
    p[2] += 0.05 * (math.cos(w) - 1.0)
    return p


def _teleop(home: list[float], seconds: float) -> Iterator[dict[str, Any]]:
    """The teleop payloads, paced at TELEOP_HZ (a late slot is sent at once, never skipped)."""
    t0 = time.perf_counter()
    for k in range(max(1, round(seconds * TELEOP_HZ))):
        t_k = t0 + k / TELEOP_HZ
        wait = t_k - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        t = t_k - t0
        wps = [
            {"pose": _circle(home, t - TELEOP_D * j), "duration": TELEOP_D}
            for j in range(TELEOP_N - 1, -1, -1)
        ]
        yield {"waypoints": wps, "on_infeasible": "tail"}


def _figures(lat: list[float], errors: dict[str, int]) -> dict[str, Any]:
    return {"latency": summarize(lat) if lat else None, "errors": errors}


def _echo(broker: str, home: list[float], seconds: float) -> dict[str, Any]:
    topic = f"bench/echo/{uuid.uuid4().hex[:8]}"
    client = _Mqtt(broker, "bench")
    client.subscribe(f"{topic}/ready")
    client.subscribe(f"{topic}/rep")
    code = f"from wosplan.bench.mqtt import _echo_main; _echo_main({broker!r}, {topic!r})"
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL)
    try:
        client.take(f"{topic}/ready")
        lat = []
        for k, payload in enumerate(_teleop(home, seconds)):
            body = json.dumps({"id": k, "type": "rt-move-cartesian", "payload": payload,
                               "reply_to": f"{topic}/rep"}).encode()  # fmt: skip
            t0 = time.perf_counter()
            client.c.publish(f"{topic}/req", body, qos=1)
            t1, _ = client.take(f"{topic}/rep")
            lat.append((t1 - t0) * 1e3)
        return _figures(lat, {})
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:  # a SIGINT that landed inside paho's own code: stop it
            proc.kill()
            proc.wait(10)
        client.close()


def _teleop_ws(url: str, home: list[float], seconds: float) -> dict[str, Any]:
    from websockets.sync.client import connect

    lat, errors = [], {}
    with connect(url.replace("http://", "ws://") + "/v1/ws", max_size=None) as ws:
        for k, payload in enumerate(_teleop(home, seconds)):
            frame = json.dumps({"id": k, "robot_id": "fr3", "type": "rt-move-cartesian", "payload": payload})
            t0 = time.perf_counter()
            ws.send(frame)
            reply = json.loads(ws.recv(timeout=30))
            lat.append((time.perf_counter() - t0) * 1e3)
            if not reply["ok"]:
                errors[reply["error"]["code"]] = errors.get(reply["error"]["code"], 0) + 1
    return _figures(lat, errors)


def _teleop_mqtt(broker: str, name: str, home: list[float], seconds: float) -> dict[str, Any]:
    client = _Mqtt(broker, "bench")
    reply_to = f"bench/reply/{uuid.uuid4().hex[:8]}"
    client.subscribe(reply_to)
    try:
        lat, errors = [], {}
        for k, payload in enumerate(_teleop(home, seconds)):
            body = json.dumps(
                {"id": k, "type": "rt-move-cartesian", "payload": payload, "reply_to": reply_to}
            )
            t0 = time.perf_counter()
            client.c.publish(f"wos/{name}/fr3/request", body.encode(), qos=1)
            t1, raw = client.take(reply_to)
            lat.append((t1 - t0) * 1e3)
            reply = json.loads(raw)
            if reply.get("id") != k:
                raise WosplanError(f"reply id {reply.get('id')} for request {k}")
            if not reply["ok"]:
                errors[reply["error"]["code"]] = errors.get(reply["error"]["code"], 0) + 1
        return _figures(lat, errors)
    finally:
        client.close()


def _fanout(broker: str, name: str, url: str, n: int, seconds: float, rate: float) -> dict[str, Any]:
    import httpx

    topic = f"wos/{name}/fr3/state"
    subs = [_Mqtt(broker, f"sub{i}") for i in range(n)]
    try:
        for s in subs:
            s.subscribe(topic)
        for s in subs:
            s.take(topic)  # subscribed and flowing
        best = (math.inf, 0.0)
        with httpx.Client(base_url=url, timeout=10) as http:
            for _ in range(20):  # the offset of the quickest round trip is the tightest
                t_a = time.perf_counter()
                clock = http.get("/v1/clock").json()["time"]
                t_b = time.perf_counter()
                best = min(best, (t_b - t_a, clock - 0.5 * (t_a + t_b)))
        offset = best[1]  # robot clock = perf_counter + offset
        t0 = time.perf_counter()
        time.sleep(seconds)
        t1 = time.perf_counter()
        arrivals: dict[float, list[float]] = {}
        rates = []
        for s in subs:
            with s.cond:
                msgs = list(s.got[topic])
            inside = [(t, p) for t, p in msgs if t0 <= t <= t1]
            rates.append(len(inside) / (t1 - t0))
            for t, p in inside:
                arrivals.setdefault(json.loads(p)["data"]["time"], []).append(t)
        full = [ts for ts in arrivals.values() if len(ts) == n]
        spread = [(max(ts) - min(ts)) * 1e3 for ts in full]
        age = [(t + offset - st) * 1e3 for st, ts in arrivals.items() for t in ts]
        return {
            "subscribers": n,
            "rate_hz": rate,
            "received_hz": {
                "min": float(min(rates)),
                "mean": float(np.mean(rates)),
                "max": float(max(rates)),
            },
            "spread": summarize(spread) if spread else None,
            "age": summarize(age) if age else None,
        }
    finally:
        for s in subs:
            s.close()


def run(
    broker: str | None = None, *, seconds: float = 5.0, subscribers: int = 10, state_hz: float = 50.0
) -> dict[str, Any]:
    """Every scenario against one daemon and one broker; the figures as a JSON-able dict."""
    import httpx

    name = f"bench{uuid.uuid4().hex[:6]}"
    with contextlib.ExitStack() as stack:
        url_broker = broker or stack.enter_context(_own_broker())
        mqtt_args = ["--mqtt", url_broker, "--mqtt-name", name, "--mqtt-state-hz", f"{state_hz:g}"]
        url = stack.enter_context(spawn_daemon(extra_args=mqtt_args)).url
        home = httpx.get(url + "/v1/robots/fr3/state", timeout=10).json()["pose"]
        parts = urlsplit(url_broker)
        public = f"{parts.scheme}://{parts.hostname}:{parts.port or ''}"  # no credentials in the output
        out: dict[str, Any] = {"broker": public, "own_broker": broker is None, "seconds": seconds}
        out["loadavg_before"] = os.getloadavg()[0]
        out["echo_mqtt"] = _echo(url_broker, home, seconds)
        out["teleop_ws"] = _teleop_ws(url, home, seconds)
        time.sleep(0.5)
        out["teleop_mqtt"] = _teleop_mqtt(url_broker, name, home, seconds)
        out["fanout"] = _fanout(url_broker, name, url, subscribers, seconds, state_hz)
    out["loadavg_after"] = os.getloadavg()[0]
    floor = out["echo_mqtt"]["latency"]
    for key in ("teleop_ws", "teleop_mqtt"):
        lat = out[key]["latency"]
        if lat and floor:
            out[key]["p50_over_echo"] = lat["p50_ms"] / floor["p50_ms"]
            out[key]["p99_over_echo"] = lat["p99_ms"] / floor["p99_ms"]
    return out


def format_text(r: dict[str, Any]) -> str:
    lines = [f"broker {r['broker']}{' (started for this run)' if r['own_broker'] else ''}, "
             f"{r['seconds']:g} s per scenario, load average {r['loadavg_before']:.1f} -> "
             f"{r['loadavg_after']:.1f} (cores: {os.cpu_count()})", "", summary_header(26)]  # fmt: skip
    for key, label in (("echo_mqtt", "bare MQTT echo (floor)"), ("teleop_ws", "teleop over /v1/ws"),
                       ("teleop_mqtt", "teleop through broker")):  # fmt: skip
        fig = r[key]
        if fig["latency"]:
            line = format_summary(label, fig["latency"], 26)
            if "p50_over_echo" in fig:
                line += f"   p50 {fig['p50_over_echo']:.2f}x echo"
            if fig["errors"]:
                line += f"   errors {fig['errors']}"
            lines.append(line)
    f = r["fanout"]
    rx = f["received_hz"]
    lines += ["", f"state fan-out to {f['subscribers']} subscribers at {f['rate_hz']:g} Hz: received "
              f"{rx['min']:.1f} .. {rx['max']:.1f} Hz per subscriber (mean {rx['mean']:.1f})"]  # fmt: skip
    for key, label in (("spread", "arrival spread of a message"), ("age", "age on arrival (<= +1 tick)")):
        if f[key]:
            lines.append(format_summary(label, f[key], 30))
    return "\n".join(lines)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Register ``wosplan bench mqtt``."""
    p = sub.add_parser(
        "mqtt",
        help="the MQTT bridge through a broker, beside the WebSocket and a bare MQTT echo",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument(
        "--broker", metavar="URL", help="mqtt://HOST:PORT (default: a mosquitto started for the run)"
    )
    p.add_argument("--seconds", type=float, default=5.0, help="length of each scenario [s] (default 5)")
    p.add_argument(
        "--subscribers", type=int, default=10, help="state subscribers of the fan-out (default 10)"
    )
    p.add_argument("--state-hz", type=float, default=50.0, help="the daemon's state rate [Hz] (default 50)")
    p.add_argument("--json", action="store_true", help="print one JSON object with every figure")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: argparse.Namespace) -> int:
    try:
        r = run(args.broker, seconds=args.seconds, subscribers=args.subscribers, state_hz=args.state_hz)
    except WosplanError as exc:
        print(f"wosplan bench mqtt: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(r, indent=2) if args.json else format_text(r))
    return 0
