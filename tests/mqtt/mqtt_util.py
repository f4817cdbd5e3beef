"""Helpers of the MQTT tests: a real mosquitto on a free loopback port, daemons bridged to it, and a
test client that waits on conditions (never on time)."""

from __future__ import annotations

import contextlib
import getpass
import os
import queue
import shutil
import signal
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import orjson
import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from wosplan.config import load_cell
from wosplan.server.app import create_app
from wosplan.server.config import ServerSettings
from wosplan.server.mqtt import MqttBridge, install
from wosplan.server.run import check_mqtt, connect_mqtt, serve_in_thread
from wosplan.service.cell import CellService
from wosplan.service.robot import ServiceLimits

WAIT = 30.0  # [s] the longest any condition is waited for (a failure, not a figure)


def mosquitto_path() -> str:
    path = shutil.which("mosquitto") or (
        "/usr/sbin/mosquitto" if os.access("/usr/sbin/mosquitto", os.X_OK) else None
    )
    if path is None:
        if os.environ.get("CI"):
            pytest.fail("mosquitto is not installed (.ci/run installs Debian's mosquitto)")
        pytest.skip("mosquitto is not installed (apt-get install mosquitto)")
    return path


def make_certs(folder: Path) -> tuple[Path, Path, Path]:
    """A throw-away CA and a server certificate for 127.0.0.1 signed by it (openssl CLI)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    folder.mkdir(parents=True, exist_ok=True)
    ca, ca_key = folder / "ca.crt", folder / "ca.key"
    crt, key, csr = folder / "server.crt", folder / "server.key", folder / "server.csr"
    ext = folder / "san.ext"
    ext.write_text("subjectAltName=IP:127.0.0.1\n")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for cmd in (
        ["req", "-x509", *ec, "-keyout", ca_key, "-out", ca, "-days", "2", "-subj", "/CN=wosplan test CA"],
        ["req", *ec, "-keyout", key, "-out", csr, "-subj", "/CN=127.0.0.1"],
        ["x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-out", crt],
    ):
        extra = ["-days", "2", "-extfile", str(ext)] if cmd[0] == "x509" else []
        subprocess.run(["openssl", *map(str, cmd), *extra], check=True, capture_output=True)
    for p in (key, ca_key):
        p.chmod(0o644)  # mosquitto may read it as another user
    return ca, crt, key


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(cond: Callable[[], Any], what: str, timeout: float = WAIT) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


class Broker:
    """mosquitto with its own config in ``folder``, on a free 127.0.0.1 port; stopped by its pid."""

    def __init__(
        self,
        folder: Path,
        *,
        users: dict[str, str] | None = None,
        acl: str | None = None,
        tls: tuple[Path, Path, Path] | None = None,
    ) -> None:
        self.exe = mosquitto_path()
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        lines = [
            f"listener {self.port} 127.0.0.1",
            "persistence false",
            f"user {getpass.getuser()}",  # as root: stay root, so it can read the files below
            "log_dest stderr",
            "log_type error",
            "log_type warning",
            "log_type notice",
        ]
        self.tls = tls is not None
        if tls is not None:  # (CA, server certificate, server key)
            lines += [f"cafile {tls[0]}", f"certfile {tls[1]}", f"keyfile {tls[2]}"]
        if users:
            pwfile = folder / "passwd"
            for i, (user, password) in enumerate(users.items()):
                flags = ["-c"] if i == 0 else []
                subprocess.run(["mosquitto_passwd", *flags, "-b", str(pwfile), user, password], check=True)
            lines += ["allow_anonymous false", f"password_file {pwfile}"]
        else:
            lines.append("allow_anonymous true")
        if acl is not None:
            (folder / "acl").write_text(acl)
            lines.append(f"acl_file {folder / 'acl'}")
        self.conf = folder / "mosquitto.conf"
        self.conf.write_text("\n".join(lines) + "\n")
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://127.0.0.1:{self.port}"

    def start(self) -> None:
        log = open(self.folder / f"mosquitto-{self.starts}.log", "wb")  # noqa: SIM115 - kept by the process
        self.starts += 1
        self.proc = subprocess.Popen([self.exe, "-c", str(self.conf)], stdout=log, stderr=log)
        log.close()

        def up() -> bool:
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise AssertionError(f"mosquitto exited: {self.log()}")
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", self.port)) == 0

        wait_until(up, "mosquitto to listen")

    def log(self) -> str:
        return "\n".join(p.read_text(errors="replace") for p in sorted(self.folder.glob("mosquitto-*.log")))

    def kill(self) -> None:
        """SIGKILL (no clean shutdown: clients see the connection drop)."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()


@contextlib.contextmanager
def running_broker(folder: Path, **kw: Any) -> Iterator[Broker]:
    broker = Broker(folder, **kw)
    broker.start()
    try:
        yield broker
    finally:
        broker.stop()


@dataclass
class Msg:
    topic: str
    payload: bytes
    retain: bool
    corr: bytes | None

    def json(self) -> Any:
        return orjson.loads(self.payload)


class Client:
    """A paho MQTT 5 test client that records every message; re-subscribes on every connect."""

    def __init__(
        self,
        broker: Broker,
        *,
        username: str | None = None,
        password: str | None = None,
        name: str = "op",
        tls_ca: str | None = None,
    ) -> None:
        self.name = f"{name}-{uuid.uuid4().hex[:6]}"
        self.reply_to = f"test/reply/{self.name}"
        self.messages: list[Msg] = []
        self.lock = threading.Lock()
        self.topics: list[str] = [self.reply_to]
        self.connects = 0
        self.acks: queue.Queue[tuple[int, Any]] = queue.Queue()
        self.c = paho.Client(CallbackAPIVersion.VERSION2, client_id=self.name, protocol=paho.MQTTv5)
        if username:
            self.c.username_pw_set(username, password)
        if tls_ca is not None:
            self.c.tls_set(ca_certs=tls_ca)
        self.c.reconnect_delay_set(0.1, 1)
        self.c.on_connect = self._on_connect
        self.c.on_message = self._on_message
        self.c.on_publish = lambda _c, _u, mid, rc, _p: self.acks.put((mid, rc))
        self.c.connect("127.0.0.1", broker.port, 15)
        self.c.loop_start()
        wait_until(lambda: self.connects > 0, "the test client to connect")

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any, properties: Any) -> None:
        if reason.is_failure:
            return
        for t in self.topics:
            client.subscribe(t, qos=1)
        self.connects += 1

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        corr = getattr(msg.properties, "CorrelationData", None)
        with self.lock:
            self.messages.append(Msg(msg.topic, bytes(msg.payload), bool(msg.retain), corr))

    def subscribe(self, topic: str) -> None:
        self.topics.append(topic)
        self.c.subscribe(topic, qos=1)

    def seen(self, pred: Callable[[Msg], bool]) -> list[Msg]:
        with self.lock:
            return [m for m in self.messages if pred(m)]

    def wait_for(self, pred: Callable[[Msg], bool], what: str, n: int = 1) -> list[Msg]:
        return wait_until(lambda: (lambda got: got if len(got) >= n else None)(self.seen(pred)), what)

    def publish(
        self,
        topic: str,
        payload: bytes | str | dict[str, Any],
        *,
        response_topic: str | None = None,
        corr: bytes | None = None,
        qos: int = 1,
    ) -> Any:
        if isinstance(payload, dict):
            payload = orjson.dumps(payload)
        props = None
        if response_topic is not None or corr is not None:
            props = Properties(PacketTypes.PUBLISH)
            if response_topic is not None:
                props.ResponseTopic = response_topic
            if corr is not None:
                props.CorrelationData = corr
        info = self.c.publish(topic, payload, qos=qos, properties=props)
        return info

    def reply(self, rid: Any, n: int = 1) -> list[dict[str, Any]]:
        msgs = self.wait_for(
            lambda m: m.topic == self.reply_to and m.json().get("id") == rid, f"the reply to {rid!r}", n
        )
        return [m.json() for m in msgs]

    def request(
        self, daemon: str, robot: str, typ: str, payload: Any = None, rid: Any = None, prefix: str = "wos"
    ) -> dict[str, Any]:
        rid = rid if rid is not None else uuid.uuid4().hex
        env: dict[str, Any] = {"id": rid, "type": typ, "reply_to": self.reply_to}
        if payload is not None:
            env["payload"] = payload
        self.publish(f"{prefix}/{daemon}/{robot}/request", env)
        return self.reply(rid)[0]

    def close(self) -> None:
        self.c.disconnect()
        self.c.loop_stop()


@dataclass
class Daemon:
    """An in-process lockstep daemon bridged to a broker (built as ``wosplan serve`` builds one)."""

    name: str
    url: str
    cell: CellService
    http: httpx.Client
    bridge: MqttBridge

    def advance(self, seconds: float) -> float:
        r = self.http.post("/v1/sim/advance", json={"seconds": seconds})
        assert r.status_code == 200, r.text
        return r.json()["time"]

    def state(self, robot: str) -> dict[str, Any]:
        r = self.http.get(f"/v1/robots/{robot}/state")
        assert r.status_code == 200, r.text
        return r.json()

    def motion(self, robot: str, motion_id: str) -> dict[str, Any]:
        r = self.http.get(f"/v1/robots/{robot}/motions/{motion_id}")
        assert r.status_code == 200, r.text
        return r.json()


CELL_ROBOT = {
    "fr3": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    "lite6": [0.0, 1.5, 0.0, 0.0, 0.0, 0.0],
    "ur5": [0.0, -1.5, 0.0, 0.0, 0.0, 0.0],
}


def write_cell(folder: Path, robots: list[str]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"cell-{'-'.join(robots)}.toml"
    text = "physics_dt = 0.001\ngravity = -9.81\n"
    for r in robots:
        text += f'\n[[robots]]\nfile = "{r}.toml"\nbase_pose = {CELL_ROBOT[r]}\n'
    path.write_text(text)
    return path


@contextlib.contextmanager
def running_daemon(
    folder: Path, name: str, robots: list[str], broker: Broker, **settings: Any
) -> Iterator[Daemon]:
    """Lockstep cell (parked at t = 0) + app + the MQTT bridge + uvicorn on a free loopback port."""
    settings = {
        "log_level": "warning",
        "mqtt": broker.url,
        "mqtt_name": name,
        "mqtt_state_hz": 20.0,
        **settings,
    }
    cfg = ServerSettings(**settings)
    bridge = connect_mqtt(cfg, check_mqtt(cfg))
    assert bridge is not None
    cell = CellService(
        load_cell(write_cell(folder, robots)), clock_mode="lockstep", limits=ServiceLimits(max_waypoints=200)
    )
    try:
        app = create_app(cell, max_body_bytes=cfg.max_body_bytes, owns_cell=True, start_paused=True)
        install(app, bridge)
        with serve_in_thread(app, cfg, thread_name=f"test-uvicorn-{name}") as srv:
            http = httpx.Client(base_url=srv.url, timeout=30)
            try:
                yield Daemon(name, srv.url, cell, http, bridge)
            finally:
                http.close()
    finally:
        cell.stop()
        bridge.close()
        mine = f"paho-mqtt-client-wosplan-{name}-"
        left = [t.name for t in threading.enumerate() if t.name.startswith(mine)]
        assert not left, f"the bridge's network thread is still running: {left}"


def joint_move(q: list[float], delta: float, duration: float = 0.5) -> dict[str, Any]:
    return {"waypoints": [{"q": [v + delta for v in q], "duration": duration}]}
