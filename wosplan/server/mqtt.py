"""The MQTT bridge: the daemon as a client of a broker, with the envelope and semantics of ``/v1/ws``.

Topics (``P`` the prefix, ``D`` the daemon's name; docs/api.md, docs/design/mqtt.md):

* ``P/D/<robot>/request`` (subscribed, QoS 1): ``{"id", "type", "payload", "reply_to"}``; the
  answer ``{"id", "ok", "result" | "error"}`` goes to the MQTT 5 response topic when the message
  has one (with its correlation data), else to ``reply_to``;
* ``P/D/<robot>/state`` (QoS 0, at ``state_hz``) and ``P/D/<robot>/motion`` (QoS 1): the WS
  topics' frames;
* ``P/D/info`` (retained): the robots; ``P/D/online`` (retained): ``{"online": true}``, and the
  broker's last will ``{"online": false}`` when the daemon dies.

Threads: paho's network thread only hands each message to the event loop
(``call_soon_threadsafe``); parsing, validation and :meth:`Daemon.submit` run there exactly as for
a WebSocket frame, and planning runs on the robot's thread. Publishing only queues the packet for
the network thread, so the loop never waits on the broker.

Redelivery: a request is named by its reply topic, its robot and its ``id`` (or, without an id,
its correlation data), and remembered with a hash of its type and payload. The replies of the last
:data:`RECENT_IDS` requests of each of the last :data:`REQUESTERS` reply topics are kept for
:data:`REDELIVERY_S`; a request seen again is not run again, it gets the stored reply (or the reply
of the running original when that comes). The same name with another content is refused: it is a
new request under a reused id, and answering it with the old reply would hide that it never ran.

Fairness: one MQTT connection carries every client's requests, so it is never paused; instead at
most :data:`MAX_PER_LANE` requests may wait on one robot lane and :data:`MAX_PER_REQUESTER` on one
reply topic (beyond that a request is refused), so one busy robot or requester cannot lock out the
others. :data:`MAX_IN_FLIGHT` caps the whole bridge as a backstop.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import hashlib
import logging
import os
import socket
import ssl
import threading
import time
import uuid
from collections import Counter, OrderedDict
from collections.abc import AsyncIterator, Callable, Coroutine
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import unquote, urlsplit

import orjson
import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.subscribeoptions import SubscribeOptions

from wosplan.errors import ConfigError, PayloadTooLargeError, ValidationError, WosplanError
from wosplan.server.config import env_var, serve_flag
from wosplan.server.envelope import BODIES, MOTION_TYPES, after_lane, dumps, err_frame, load_object, ok_frame
from wosplan.server.schemas import parse

if TYPE_CHECKING:
    from fastapi import FastAPI

    from wosplan.server.config import ServerSettings
    from wosplan.server.daemon import Daemon
    from wosplan.service.robot import RobotService

__all__ = [
    "MAX_IN_FLIGHT",
    "MAX_PER_LANE",
    "MAX_PER_REQUESTER",
    "MQTT_TYPES",
    "RECENT_IDS",
    "REDELIVERY_S",
    "REQUESTERS",
    "BrokerOptions",
    "BrokerRefusedError",
    "MqttBridge",
    "broker_options",
    "install",
]

log = logging.getLogger("wosplan.server.mqtt")

#: Requests outstanding on one robot lane (a robot's arm, or its gripper) before new ones are refused.
MAX_PER_LANE = 64
#: Requests outstanding for one reply topic (one requester) before new ones are refused.
MAX_PER_REQUESTER = 64
#: Requests the bridge has outstanding (all lanes and requesters): a backstop over the caps above.
MAX_IN_FLIGHT = 1024
#: Replies kept per reply topic, and reply topics kept, for redelivered requests.
RECENT_IDS, REQUESTERS = 256, 1024
#: Seconds a reply is kept for a redelivered copy (a broker redelivers within its retry window).
REDELIVERY_S = 60.0
#: QoS 1 messages paho queues while the broker is away (motion events, replies); then dropped.
MAX_QUEUED = 4096
#: The request types of the MQTT envelope (subscriptions are the broker's business).
MQTT_TYPES = ("rt-move-cartesian", "rt-move-joint", "stop", "gripper", "get-state")

_ENVELOPE_KEYS = frozenset(("id", "type", "payload", "reply_to", "robot_id"))
_ONLINE = b'{"online":true}'
_OFFLINE = b'{"online":false}'


class BrokerRefusedError(WosplanError):
    """The broker cannot be reached or refused the bridge at start-up (never sent on the wire)."""


@dataclass(frozen=True)
class BrokerOptions:
    """Where and how the bridge connects (built from the settings by :func:`broker_options`).

    host / port: the broker. tls: connect with TLS (``mqtts://`` or ``--mqtt-tls``), verifying the
    broker against ``ca_file`` (default: the system's CAs); cert_file / key_file: a client
    certificate. username / password: broker credentials. name: this daemon's topic level;
    prefix: the first topic level(s). state_hz: rate of the ``state`` topics [Hz].
    reconnect_min / reconnect_max: the reconnect backoff, doubling from min to max [s].
    """

    host: str
    port: int
    name: str
    prefix: str = "wos"
    tls: bool = False
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    state_hz: float = 10.0
    keepalive: int = 15
    reconnect_min: float = 0.25
    reconnect_max: float = 30.0

    @property
    def url(self) -> str:
        """The broker URL without credentials (for messages)."""
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    @property
    def base(self) -> str:
        """``prefix/name``: every topic of this daemon is below it."""
        return f"{self.prefix}/{self.name}"


def _option(field: str) -> str:
    """How a user sets ``field``: its serve flag and its environment variable."""
    return f"{serve_flag(field)} ({env_var(field)})"


def _check_level(value: str, field: str, *, multi: bool = False) -> str:
    bad = [c for c in ("+", "#", "\x00") if c in value]
    if not value or bad or (not multi and "/" in value) or (multi and "" in value.split("/")):
        raise ConfigError(
            f"{_option(field)} {value!r} is not a usable MQTT topic level: it must be non-empty "
            f"without '+', '#'{'' if multi else ', /'} or NUL",
            field=field,
        )
    return value


def _check_tls_files(settings: ServerSettings, tls: bool) -> None:
    """TLS files only with TLS, each one a readable file, a key only with its certificate: paho would
    ignore them without TLS, or fail with a traceback on one it cannot read."""
    given = [f for f in ("mqtt_ca_file", "mqtt_cert_file", "mqtt_key_file") if getattr(settings, f)]
    if given and not tls:
        raise ConfigError(
            f"{_option(given[0])} is for TLS, and the bridge would connect without it: use "
            "mqtts://HOST[:PORT] or --mqtt-tls",
            field=given[0],
        )
    for f in given:
        path = getattr(settings, f)
        if not (os.path.isfile(path) and os.access(path, os.R_OK)):
            raise ConfigError(f"{_option(f)} {path!r} is not a readable file", field=f)
    if settings.mqtt_key_file and not settings.mqtt_cert_file:
        raise ConfigError(
            "--mqtt-key-file is the key of a client certificate: give --mqtt-cert-file too",
            field="mqtt_cert_file",
        )


def broker_options(settings: ServerSettings) -> BrokerOptions:
    """The bridge's options from ``settings.mqtt*`` (raises ConfigError naming what is wrong)."""
    url = settings.mqtt or ""
    parts = urlsplit(url)
    if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
        raise ConfigError(
            f"--mqtt {url!r} is not a broker URL; use mqtt://HOST[:PORT] or mqtts://HOST[:PORT] (TLS)",
            field="mqtt",
        )
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ConfigError(f"--mqtt {url!r}: a broker URL has no path or query", field="mqtt")
    tls = parts.scheme == "mqtts" or settings.mqtt_tls
    try:
        port = parts.port or (8883 if tls else 1883)
    except ValueError as exc:
        raise ConfigError(f"--mqtt {url!r}: {exc}", field="mqtt") from None
    username = settings.mqtt_username or (unquote(parts.username) if parts.username else None)
    password = settings.mqtt_password or (unquote(parts.password) if parts.password else None)
    if password and not username:
        raise ConfigError("an MQTT password needs a username (--mqtt-username)", field="mqtt_username")
    _check_tls_files(settings, tls)
    name = settings.mqtt_name or socket.gethostname().split(".")[0] or "wosplan"
    return BrokerOptions(
        host=parts.hostname,
        port=port,
        name=_check_level(name, "mqtt_name"),
        prefix=_check_level(settings.mqtt_prefix, "mqtt_prefix", multi=True),
        tls=tls,
        username=username,
        password=password,
        ca_file=settings.mqtt_ca_file,
        cert_file=settings.mqtt_cert_file,
        key_file=settings.mqtt_key_file,
        state_hz=settings.mqtt_state_hz,
    )


@dataclass
class _Entry:
    """A request seen: its reply once known, and who waits for it meanwhile."""

    digest: bytes = b""  # hash of the request's type and payload
    born: float = 0.0  # time.monotonic() when first seen
    frame: bytes | None = None
    waiters: list[tuple[str, bytes | None]] = field(default_factory=list)


class _Recent:
    """Bounded map reply topic -> request key -> :class:`_Entry`: least recently used evicted, and
    entries older than ``window`` seconds forgotten (their id may then name a new request)."""

    def __init__(
        self, per_requester: int = RECENT_IDS, requesters: int = REQUESTERS, window: float = REDELIVERY_S
    ) -> None:
        self.per_requester = per_requester
        self.requesters = requesters
        self.window = window
        self._by: OrderedDict[str, OrderedDict[bytes, _Entry]] = OrderedDict()

    def get(self, requester: str, key: bytes, now: float) -> _Entry | None:
        ids = self._by.get(requester)
        if ids is None:
            return None
        self._by.move_to_end(requester)
        # insertion order is age order: drop the expired ones from the old end
        while ids:
            oldest = next(iter(ids.values()))
            if now - oldest.born <= self.window:
                break
            ids.popitem(last=False)
        return ids.get(key)

    def add(self, requester: str, key: bytes, digest: bytes, now: float) -> _Entry:
        ids = self._by.get(requester)
        if ids is None:
            ids = self._by[requester] = OrderedDict()
            if len(self._by) > self.requesters:
                self._by.popitem(last=False)
        self._by.move_to_end(requester)
        ids.pop(key, None)
        entry = ids[key] = _Entry(digest=digest, born=now)
        if len(ids) > self.per_requester:
            ids.popitem(last=False)
        return entry


def _no_delay(client: Any, userdata: Any, sock: Any) -> None:
    """No Nagle on the broker connection: a small reply must not wait for the ACK of the last one
    (with delayed ACKs that costs up to 40 ms a message)."""
    with contextlib.suppress(OSError, AttributeError):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class _DroppedError(Exception):
    """A message with nowhere to send its error: logged (rate-limited) and dropped."""


class MqttBridge:
    """One daemon's MQTT client: :meth:`connect` (before the cell is built), :meth:`start` with the
    daemon in the app's lifespan (subscribe, publish, serve requests), :meth:`stop` at shutdown.

    max_body_bytes: the message cap [bytes] (as the WebSocket frame cap); the broker is asked
    (MQTT 5 maximum packet size) not to deliver messages over 4 x cap + 64 KiB at all.
    """

    def __init__(self, options: BrokerOptions, *, max_body_bytes: int = 1_000_000) -> None:
        self.options = options
        self.max_body_bytes = int(max_body_bytes)
        self.daemon: Daemon | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.connected = threading.Event()
        self.connects = 0  # successful CONNACKs (reconnects are connects - 1)
        self.dropped = 0  # messages dropped without a reply
        self.duplicates = 0  # redelivered requests answered from the recent-id map
        self._recent = _Recent()
        self._lanes: dict[str, asyncio.Task[None]] = {}
        self._tasks: set[asyncio.Task[Any]] = set()
        self._in_flight = 0
        self._per_lane: Counter[str] = Counter()
        self._per_requester: Counter[str] = Counter()
        self._announce_lock = threading.Lock()
        self._stopping = False
        self._first: threading.Event | None = None
        self._first_refusal: str | None = None
        self._log_next = 0.0
        self._log_suppressed = 0
        base = options.base
        self._request_sub = f"{base}/+/request"
        self._online_topic = f"{base}/online"
        self._info_topic = f"{base}/info"
        self.client = self._make_client()

    # -- the paho client ---------------------------------------------------------------------------
    def _make_client(self) -> paho.Client:
        o = self.options
        client = paho.Client(
            CallbackAPIVersion.VERSION2,
            client_id=f"wosplan-{o.name}-{uuid.uuid4().hex[:8]}",
            protocol=paho.MQTTv5,
        )
        client.enable_logger(logging.getLogger("wosplan.server.mqtt.paho"))
        if o.username:
            client.username_pw_set(o.username, o.password)
        if o.tls:
            client.tls_set(ca_certs=o.ca_file, certfile=o.cert_file, keyfile=o.key_file)
        client.will_set(self._online_topic, _OFFLINE, qos=1, retain=True)
        client.reconnect_delay_set(o.reconnect_min, o.reconnect_max)  # type: ignore[arg-type]
        client.max_queued_messages_set(MAX_QUEUED)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        client.on_socket_open = _no_delay
        return client

    def _connect_properties(self) -> Properties:
        props = Properties(PacketTypes.CONNECT)
        props.MaximumPacketSize = 4 * self.max_body_bytes + 65536
        return props

    def connect(self, timeout: float = 10.0) -> None:
        """Connect to the broker and wait for its answer; raises :class:`BrokerRefusedError` when it
        cannot be reached or refuses (bad credentials, not authorised), with the broker's reason."""
        o = self.options
        self._first = threading.Event()
        try:
            self.client.connect(
                o.host, o.port, o.keepalive, clean_start=True, properties=self._connect_properties()
            )
        except (OSError, ssl.SSLError, ValueError) as exc:
            raise BrokerRefusedError(
                f"cannot reach the MQTT broker at {o.url}: {exc}. Start the broker or fix --mqtt "
                "(once connected, the bridge rides out broker restarts)",
                broker=o.url,
            ) from None
        self.client.loop_start()
        if not self._first.wait(timeout):
            self.close()
            raise BrokerRefusedError(
                f"the MQTT broker at {o.url} did not answer the connection within {timeout:g} s",
                broker=o.url,
            )
        refusal = self._first_refusal
        if refusal is not None:
            self.close()
            hint = ""
            if "authori" in refusal.lower() or "password" in refusal.lower():
                hint = (
                    "; give --mqtt-username and WOSPLAN_MQTT_PASSWORD (or --mqtt-password)"
                    if not o.username
                    else "; check the username and password"
                )
            raise BrokerRefusedError(
                f"the MQTT broker at {o.url} refused the bridge: {refusal}{hint}",
                broker=o.url,
                reason=refusal,
            )

    def close(self) -> None:
        """Disconnect and stop paho's thread (idempotent; no offline message, see :meth:`stop`)."""
        self._stopping = True
        with contextlib.suppress(Exception):
            self.client.disconnect()
        self.client.loop_stop()

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any, properties: Any) -> None:
        first = self._first
        if reason.is_failure:
            if first is not None and not first.is_set():
                self._first_refusal = str(reason)
                first.set()
            else:
                log.error("the MQTT broker at %s refused the bridge: %s; retrying", self.options.url, reason)
            return
        self.connects += 1
        self.connected.set()
        if first is not None and not first.is_set():
            first.set()
        else:
            log.info("reconnected to the MQTT broker at %s", self.options.url)
        if self.daemon is not None:
            self._announce()

    def _on_disconnect(self, client: Any, userdata: Any, flags: Any, reason: Any, properties: Any) -> None:
        self.connected.clear()
        if not self._stopping:
            log.warning(
                "lost the MQTT broker at %s (%s); reconnecting (backoff %g .. %g s)",
                self.options.url,
                reason,
                self.options.reconnect_min,
                self.options.reconnect_max,
            )

    def _announce(self) -> None:
        """Subscribe to the requests and publish the retained info and online flag (every connect:
        the session is clean, so a restarted broker has forgotten both)."""
        daemon = self.daemon
        if daemon is None:
            return
        with self._announce_lock:
            # retained requests are stale by definition: the broker is asked not to send them, and
            # to keep the flag on a live one (else it clears it, and the request would run)
            options = SubscribeOptions(
                qos=1, retainHandling=SubscribeOptions.RETAIN_DO_NOT_SEND, retainAsPublished=True
            )
            self.client.subscribe(self._request_sub, options=options)
            self.client.publish(self._info_topic, self._info(daemon), qos=1, retain=True)
            self.client.publish(self._online_topic, _ONLINE, qos=1, retain=True)

    def _info(self, daemon: Daemon) -> bytes:
        cell = daemon.cell
        return dumps(
            {
                "daemon": self.options.name,
                "robots": [svc.info() for svc in cell.robots.values()],
                "clock": "lockstep" if cell.is_lockstep else "realtime",
                "state_hz": self.options.state_hz,
                "max_message_bytes": self.max_body_bytes,
                "types": list(MQTT_TYPES),
            }
        )

    def _on_message(self, client: Any, userdata: Any, msg: paho.MQTTMessage) -> None:
        loop = self.loop
        if loop is None or self._stopping:
            return
        retained = bool(msg.retain)
        if retained:
            if not msg.payload:
                return  # the broker's copy being cleared (below): nothing was asked
            # the broker would hand it to every later subscriber, maybe hours later: clear it
            client.publish(msg.topic, b"", qos=1, retain=True)
        props = getattr(msg, "properties", None)
        response = getattr(props, "ResponseTopic", None)
        corr = getattr(props, "CorrelationData", None)
        with contextlib.suppress(RuntimeError):  # the loop closed during shutdown
            loop.call_soon_threadsafe(self._handle, msg.topic, msg.payload, response, corr, retained)

    # -- lifecycle with the daemon -------------------------------------------------------------------
    async def start(self, daemon: Daemon) -> None:
        """Serve ``daemon``'s robots: publish info and online, subscribe, start the state topics."""
        for rid in daemon.cell.robots:
            _check_level(rid, "robot id")
        self.loop = asyncio.get_running_loop()
        self.daemon = daemon
        daemon.motion_listeners.add(self._on_motion)
        for svc in daemon.cell.robots.values():
            self._spawn(self._push_state(svc))
        if self.connected.is_set():
            self._announce()
        log.info(
            "MQTT bridge on %s: %s/+/request, state at %g Hz",
            self.options.url,
            self.options.base,
            self.options.state_hz,
        )

    async def stop(self) -> None:
        """Publish ``online: false`` (retained), disconnect and stop paho's thread."""
        self._stopping = True
        daemon = self.daemon
        if daemon is not None:
            daemon.motion_listeners.discard(self._on_motion)
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self.connected.is_set():
            info = self.client.publish(self._online_topic, _OFFLINE, qos=1, retain=True)
            deadline = time.monotonic() + 2.0
            while not info.is_published() and self.connected.is_set() and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        await asyncio.get_running_loop().run_in_executor(None, self.close)

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # -- publishing ------------------------------------------------------------------------------------
    def _publish_reply(self, topic: str, corr: bytes | None, frame: bytes) -> None:
        props = None
        if corr is not None:
            props = Properties(PacketTypes.PUBLISH)
            props.CorrelationData = corr
        info = self.client.publish(topic, frame, qos=1, properties=props)
        if info.rc == MQTTErrorCode.MQTT_ERR_QUEUE_SIZE:
            log.warning("MQTT reply to %s dropped: %d messages queued for the broker", topic, MAX_QUEUED)

    def _on_motion(self, robot_id: str, frame: bytes) -> None:
        self.client.publish(f"{self.options.base}/{robot_id}/motion", frame, qos=1)

    async def _push_state(self, svc: RobotService) -> None:
        assert self.daemon is not None
        daemon, client = self.daemon, self.client
        topic = f"{self.options.base}/{svc.id}/state"
        prefix = b'{"topic":"state","robot_id":' + dumps(svc.id) + b',"data":'
        period = 1.0 / self.options.state_hz
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        while True:
            if self.connected.is_set():
                client.publish(topic, prefix + daemon.state_json(svc) + b"}", qos=0)
            deadline += period
            delay = deadline - loop.time()
            if delay < -period:  # fell behind (loop busy): skip, do not burst
                deadline = loop.time()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))

    # -- requests (event loop) -------------------------------------------------------------------------
    def _reply_topic(self, topic: Any) -> str | None:
        """``topic`` when a reply may be published there, else None: a topic name (not a wildcard
        filter) and none of any daemon's own topics (an answer must never be read as a request,
        a state or the info)."""
        if not isinstance(topic, str) or not topic or len(topic) > 1024:
            return None
        if "+" in topic or "#" in topic or "\x00" in topic:
            return None
        prefix = self.options.prefix + "/"
        if topic.startswith(prefix):
            rest = topic[len(prefix) :].split("/")
            if (len(rest) == 2 and rest[1] in ("info", "online")) or (
                len(rest) == 3 and rest[2] in ("request", "state", "motion")
            ):
                return None
        return topic

    def _drop(self, topic: str, exc: WosplanError) -> None:
        self.dropped += 1
        now = time.monotonic()
        if now < self._log_next:
            self._log_suppressed += 1
            return
        more = f" ({self._log_suppressed} more dropped since the last line)" if self._log_suppressed else ""
        self._log_suppressed = 0
        self._log_next = now + 1.0
        log.warning("MQTT message on %s dropped (no reply topic): %s%s", topic, exc.message, more)

    def _handle(
        self, topic: str, payload: bytes, response: str | None, corr: bytes | None, retained: bool = False
    ) -> None:
        """Validate one request message and start it (or answer its error, or drop it); a
        ``retained`` one is refused, never run."""
        t0 = time.perf_counter()
        daemon = self.daemon
        if daemon is None or self._stopping:
            return
        robot_id = topic[len(self.options.base) + 1 : -len("/request")]
        reply = self._reply_topic(response)
        rid: Any = None
        kind = "invalid"
        try:
            try:
                req = self._envelope(payload)
                reply = reply or self._reply_topic(req.get("reply_to"))
                if reply is None:
                    raise _DroppedError(
                        ValidationError(
                            "the request has no usable reply topic: give reply_to (a topic name without "
                            "wildcards, not a daemon's own topic) or an MQTT 5 response topic",
                            field="reply_to",
                        )
                    )
                rid = req.get("id")
                if retained:
                    raise ValidationError(
                        "the request was published with the retain flag, which would hand it to every "
                        "later subscriber; it was not run, and the broker's copy was cleared. Publish "
                        "requests without retain",
                        field="retain",
                    )
                kind, svc, body, key = self._validate(req, robot_id, corr)
                digest = hashlib.blake2b(
                    orjson.dumps([kind, req.get("payload")], option=orjson.OPT_SORT_KEYS), digest_size=16
                ).digest()
                now = time.monotonic()
                entry = self._recent.get(reply, key, now)
                if entry is not None and entry.digest != digest:
                    named = f"id {rid!r}" if rid is not None else "the correlation data"
                    raise ValidationError(
                        f"id reused with a different request: {named} named another type or payload "
                        f"on this reply topic and robot within {self._recent.window:g} s; give every "
                        "request a new id (a counter per client, or a UUID)",
                        field="id",
                    )
                lane = f"{svc.id}/gripper" if kind == "gripper" else svc.id
                if entry is None:
                    self._check_caps(lane, reply, stop=kind == "stop")
            except WosplanError as exc:
                if reply is None:
                    raise _DroppedError(exc) from None
                self._publish_reply(reply, corr, err_frame(rid, exc))
                daemon.record(robot_id, kind, "mqtt", exc.code, t0)  # (an unknown id: no robot label)
                return
        except _DroppedError as dropped:
            exc = dropped.args[0]
            self._drop(topic, exc)
            daemon.record(robot_id, kind, "mqtt", exc.code, t0)
            return
        if entry is not None:  # a redelivered request: answer it, never run it again
            self.duplicates += 1
            daemon.record(svc.id, "redelivered", "mqtt", "ok", t0)
            if entry.frame is not None:
                self._publish_reply(reply, corr, entry.frame)
            else:
                entry.waiters.append((reply, corr))
            return
        entry = self._recent.add(reply, key, digest, now)
        entry.waiters.append((reply, corr))
        work: Any
        try:
            work = daemon.submit(svc, kind, body) if kind in MOTION_TYPES else None
        except WosplanError as exc:
            work = exc
        self._enqueue(lane, reply, functools.partial(self._complete, rid, svc, kind, t0, work, entry), work)

    def _check_caps(self, lane: str, reply: str, *, stop: bool = False) -> None:
        """Refuse a new request over its lane's, its requester's or the bridge's cap. A ``stop``
        gets one place beyond the lane's and the requester's caps: it overtakes the moves that
        fill them (they answer ``cancelled``), so refusing it for their number would leave the
        robot moving; a second stop behind it would add nothing."""
        extra = 1 if stop else 0
        for count, cap, what in (
            (self._per_lane[lane], MAX_PER_LANE + extra, f"on the lane {lane!r}"),
            (self._per_requester[reply], MAX_PER_REQUESTER + extra, f"for the reply topic {reply!r}"),
            (self._in_flight, MAX_IN_FLIGHT, "on the bridge"),
        ):
            if count >= cap:
                raise ValidationError(
                    f"{count} MQTT requests are outstanding {what} (the cap is {cap}); wait for replies "
                    "before sending more",
                    field="id",
                    cap=cap,
                )

    def _envelope(self, payload: bytes) -> dict[str, Any]:
        cap = self.max_body_bytes
        if len(payload) > cap:
            raise PayloadTooLargeError(
                f"the message is {len(payload)} bytes, more than the cap of {cap} bytes; send fewer "
                "waypoints per request",
                cap=cap,
                size=len(payload),
            )
        return load_object(payload, "message", '{"id", "type", "payload", "reply_to"} (UTF-8)')

    def _validate(
        self, req: dict[str, Any], robot_id: str, corr: bytes | None
    ) -> tuple[str, RobotService, Any, bytes]:
        """The type, robot, payload and redelivery key of a request (raises the contract's errors)."""
        assert self.daemon is not None
        extra = set(req) - _ENVELOPE_KEYS
        if extra:
            raise ValidationError(
                f"unknown envelope keys {sorted(extra)}; a request has only id, type, payload, reply_to "
                "(and robot_id, which must then name the topic's robot)",
                field=sorted(extra)[0],
            )
        typ = req.get("type")
        if not isinstance(typ, str) or typ not in MQTT_TYPES:
            hint = (
                f"; on MQTT subscribe to the broker topics {self.options.base}/<robot>/state and /motion"
                if typ in ("subscribe", "unsubscribe")
                else ""
            )
            got = "is missing" if "type" not in req else f"{typ!r} is not"
            raise ValidationError(
                f"type {got} one of {', '.join(MQTT_TYPES)}{hint}",
                field="type",
                accepted=list(MQTT_TYPES),
            )
        svc = self.daemon.cell.robot(robot_id)
        named = req.get("robot_id", robot_id)
        if named != robot_id:
            raise ValidationError(
                f"robot_id {named!r} is not the topic's robot {robot_id!r}; leave robot_id out (the "
                "topic names the robot)",
                field="robot_id",
            )
        rid = req.get("id")
        robot = robot_id.encode() + b"\x00"
        if rid is not None:
            key = b"i" + robot + orjson.dumps(rid, option=orjson.OPT_SORT_KEYS)
        elif corr is not None:
            key = b"c" + robot + bytes(corr)
        else:
            raise ValidationError(
                "id is required on MQTT (any JSON value, unique per reply topic): with the reply topic it "
                "names the request, so a redelivered copy is answered again instead of moving the robot "
                "twice",
                field="id",
            )
        body = parse(BODIES[typ], req.get("payload"), "payload")
        return typ, svc, body, key

    def _enqueue(
        self, lane: str, reply: str, step: Callable[[], Coroutine[Any, Any, None]], work: Any = None
    ) -> None:
        """Run ``step()`` after the lane's earlier requests (one robot's replies keep arrival order).

        The coroutine is made only when its turn comes: a lane cancelled while waiting (at stop)
        leaves no coroutine that is never awaited. ``work`` (the robot operation's future) is
        cancelled with it, so its outcome is not left unretrieved.
        """
        prev = self._lanes.get(lane)
        self._in_flight += 1
        self._per_lane[lane] += 1
        self._per_requester[reply] += 1

        async def ordered() -> None:
            try:
                await after_lane(prev, step, work)
            finally:
                self._in_flight -= 1
                for counts, name in ((self._per_lane, lane), (self._per_requester, reply)):
                    counts[name] -= 1
                    if counts[name] <= 0:
                        del counts[name]
                if self._lanes.get(lane) is task:
                    del self._lanes[lane]

        task = self._spawn(ordered())
        self._lanes[lane] = task

    async def _complete(
        self, rid: Any, svc: RobotService, kind: str, t0: float, work: Any, entry: _Entry
    ) -> None:
        assert self.daemon is not None
        daemon = self.daemon
        result: Any = None
        try:
            if isinstance(work, WosplanError):
                raise work
            result = daemon.state_json(svc) if work is None else await work
        except WosplanError as exc:
            frame, outcome = err_frame(rid, exc), exc.code
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.exception("unexpected error in MQTT %s for %s", kind, svc.id)
            internal = WosplanError(f"internal error ({type(exc).__name__}); the daemon logged it")
            frame = err_frame(rid, internal)
            outcome = "internal"
        else:
            frame, outcome = ok_frame(rid, result), "ok"
        entry.frame = frame
        waiters, entry.waiters = entry.waiters, []
        for topic, corr in waiters:
            self._publish_reply(topic, corr, frame)
        daemon.record(svc.id, kind, "mqtt", outcome, t0, result if isinstance(result, dict) else None)


def install(app: FastAPI, bridge: MqttBridge) -> None:
    """Run ``bridge`` inside ``app``'s lifespan: started once the cell runs, stopped before it stops."""
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: Any) -> AsyncIterator[Any]:
        async with inner(a) as state:
            await bridge.start(a.state.daemon)
            try:
                yield state
            finally:
                await bridge.stop()

    app.router.lifespan_context = lifespan
