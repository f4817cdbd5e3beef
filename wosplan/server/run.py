"""``wosplan serve``: build the cell, the app and a uvicorn server, and run until Ctrl-C.

Start-up and shutdown run in the app's lifespan (the app owns the cell): Ctrl-C makes uvicorn
close the connections, then the lifespan stops the planning threads, the dispatchers and the
physics thread, and closes pybullet. :func:`serve` then checks that no thread is left behind.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import signal
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import uvicorn

from wosplan.dispatch.priority import apply_realtime_priority, request_priorities
from wosplan.errors import ServeRefusedError
from wosplan.runtime.heap import freeze_startup_heap
from wosplan.server.config import ServerSettings, env_var, serve_flag
from wosplan.server.logs import configure_logging

if TYPE_CHECKING:
    from wosplan.server.mqtt import BrokerOptions, MqttBridge

__all__ = [
    "BackgroundServer",
    "ServeRefusedError",
    "bind_listener",
    "check_bind",
    "check_mqtt",
    "configure_logging",
    "is_loopback",
    "serve",
    "serve_in_thread",
    "uvicorn_config",
]

log = logging.getLogger("wosplan.server")

#: How long shutdown waits, all together, for threads still ending before it names them [s].
STRAY_WAIT_S = 2.0


def is_loopback(host: str) -> bool:
    """True when ``host`` names only loopback addresses (``127.0.0.0/8``, ``::1``, ``localhost``)."""
    if host in ("", "0.0.0.0", "::"):
        return False
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def check_bind(settings: ServerSettings) -> None:
    """Refuse a non-loopback host without a token (raises :class:`ServeRefusedError`)."""
    if not settings.token and not is_loopback(settings.host):
        raise ServeRefusedError(
            f"refusing to listen on {settings.host!r} without a token: anyone who can reach it could "
            "move the robots. Set --token TOKEN (or WOSPLAN_TOKEN) or listen on loopback "
            "(--host 127.0.0.1)."
        )


def bind_listener(settings: ServerSettings) -> socket.socket:
    """The daemon's listening socket, bound before anything is built: a port in use is refused at
    once (:class:`ServeRefusedError`) instead of after the cell and its physics have started."""
    family = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((settings.host.strip("[]"), settings.port))
        sock.listen(2048)  # (with SO_REUSEADDR a second socket could still bind until one listens)
    except OSError as exc:
        sock.close()
        raise ServeRefusedError(
            f"cannot listen on {settings.host}:{settings.port}: {exc.strerror or exc}; pass another "
            "--port, or stop what holds this one"
        ) from None
    return sock


#: The settings that only the MQTT bridge reads, with their defaults.
_MQTT_DEFAULTS = {
    f: ServerSettings.model_fields[f].default
    for f in ServerSettings.model_fields
    if f.startswith("mqtt_")
}


def check_mqtt(settings: ServerSettings) -> BrokerOptions | None:
    """The MQTT bridge's options (None without ``--mqtt``). Refuses (:class:`ServeRefusedError`) a
    bad URL or name, MQTT options without ``--mqtt``, TLS files without TLS or that cannot be
    read, a missing paho-mqtt, and a broker off loopback that would not know who we are:
    without a username and password or a TLS client certificate (TLS alone only hides the traffic;
    anyone who reaches the broker could still publish requests as this daemon's clients do)."""
    if not settings.mqtt:
        unused = [f for f, default in _MQTT_DEFAULTS.items() if getattr(settings, f) != default]
        if unused:
            flags = ", ".join(f"{serve_flag(f)} ({env_var(f)})" for f in unused)
            raise ServeRefusedError(
                f"{flags} set without --mqtt (WOSPLAN_MQTT), the broker URL: no MQTT bridge would "
                "start. Give the broker (--mqtt mqtt://HOST[:PORT]) or drop the MQTT options."
            )
        return None
    try:
        from wosplan.server.mqtt import broker_options
    except ImportError as exc:
        if not (exc.name or "").startswith("paho"):
            raise
        raise ServeRefusedError("--mqtt needs paho-mqtt 2: pip install 'wosplan[mqtt]'") from None
    from wosplan.errors import WosplanError

    try:
        options = broker_options(settings)
    except WosplanError as exc:
        raise ServeRefusedError(str(exc)) from exc
    identified = bool(options.username and options.password) or bool(options.tls and options.cert_file)
    if not identified and not is_loopback(options.host):
        raise ServeRefusedError(
            f"refusing to connect to the MQTT broker {options.url} without credentials: a broker that "
            "lets this daemon in anonymously lets anyone in to move the robots (TLS alone only hides "
            "the traffic). Set --mqtt-username and WOSPLAN_MQTT_PASSWORD, or a TLS client "
            "certificate (mqtts:// with --mqtt-cert-file and --mqtt-key-file), or use a broker on "
            "loopback."
        )
    return options


def connect_mqtt(settings: ServerSettings, options: BrokerOptions | None) -> MqttBridge | None:
    """The connected MQTT bridge for ``options`` (None without); refused when the broker is
    unreachable or refuses the credentials (:class:`ServeRefusedError` with the broker's reason)."""
    if options is None:
        return None
    from wosplan.errors import WosplanError
    from wosplan.server.mqtt import MqttBridge

    bridge = MqttBridge(options, max_body_bytes=settings.max_body_bytes)
    try:
        bridge.connect()
    except WosplanError as exc:
        raise ServeRefusedError(str(exc)) from exc
    return bridge


def check_physics(settings: ServerSettings) -> None:
    """Refuse ``physics=process`` where it cannot run (raises :class:`ServeRefusedError`)."""
    from wosplan.errors import ValidationError
    from wosplan.runtime import resolve_physics

    try:
        resolve_physics(settings.physics, settings.clock, settings.gui)
    except ValidationError as exc:
        raise ServeRefusedError(str(exc)) from exc


class _ClientFrameErrorFilter(logging.Filter):
    """uvicorn logs a client's invalid UTF-8 text frame at ERROR with a traceback: any client could
    fill the daemon's log. Turn it into one WARNING line (the connection is closed with 1007)."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, UnicodeDecodeError):
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.msg, record.args = (
                "a client sent invalid UTF-8 in a WebSocket text frame; closed (1007)",
                (),
            )
            record.exc_info, record.exc_text = None, None
        return True


def _install_log_filters() -> None:
    logger = logging.getLogger("uvicorn.error")
    if not any(isinstance(f, _ClientFrameErrorFilter) for f in logger.filters):
        logger.addFilter(_ClientFrameErrorFilter())


def _urls(listener: socket.socket) -> tuple[str, str]:
    """The base URLs (``http://HOST:PORT``, ``ws://HOST:PORT``) a bound listener serves."""
    host, port = listener.getsockname()[:2]
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{port}", f"ws://{host}:{port}"


def uvicorn_config(app: object, settings: ServerSettings) -> uvicorn.Config:
    """The uvicorn configuration the daemon runs with (also used by the tests' server fixture)."""
    from wosplan.server.app import ws_max_size_for
    from wosplan.server.timeouts import http_protocol

    _install_log_filters()
    return uvicorn.Config(
        app,  # type: ignore[arg-type]
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level.lower(),
        access_log=False,  # one structured line per request comes from wosplan.access instead
        lifespan="on",
        http=http_protocol(settings.request_timeout),
        ws_max_size=ws_max_size_for(settings.max_body_bytes),
        ws_ping_interval=20.0,
        ws_per_message_deflate=settings.ws_compression,
        timeout_graceful_shutdown=5,
        log_config=None,
    )


@dataclass(frozen=True)
class BackgroundServer:
    """A uvicorn server run by :func:`serve_in_thread`: its loopback ``port`` and ``thread``."""

    port: int
    thread: threading.Thread

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/ws"


def _raise_event_loop(settings: ServerSettings) -> None:
    """The calling thread, which is about to run the event loop, at SCHED_FIFO N - 2 under
    ``rt_priority`` N (:func:`~wosplan.dispatch.priority.request_priorities`). What it starts
    begins at normal priority."""
    loop_priority = request_priorities(settings.rt_priority)[0]
    if loop_priority is not None:
        apply_realtime_priority(loop_priority, "event loop", reset_on_fork=True)


@contextlib.contextmanager
def serve_in_thread(
    app: object,
    settings: ServerSettings,
    *,
    start_timeout: float = 30.0,
    thread_name: str = "wosplan-uvicorn",
) -> Iterator[BackgroundServer]:
    """Run ``app`` under uvicorn on a free 127.0.0.1 port in a background thread until the ``with``
    block ends (the examples' embedded daemon, the tests' server, ``bench e2e --daemon inprocess``).

    settings: as for :func:`uvicorn_config` (host and port are replaced by the free loopback port).
    Raises :class:`ServeRefusedError` when uvicorn dies or does not start within ``start_timeout``
    [s]. On exit the server is asked to stop and its thread joined (20 s at most); stopping the
    cell is the caller's.
    """
    sock = bind_listener(settings.model_copy(update={"host": "127.0.0.1", "port": 0}))
    port = int(sock.getsockname()[1])
    loopback = settings.model_copy(update={"host": "127.0.0.1", "port": port})
    server = uvicorn.Server(uvicorn_config(app, loopback))
    exit_code: list[object] = []

    def run() -> None:
        _raise_event_loop(settings)
        # uvicorn ends a failed start-up (the app's lifespan raised, the socket is unusable) with
        # sys.exit(3); in a thread that would be an unhandled exception. Keep the code for the error.
        try:
            server.run(sockets=[sock])
        except SystemExit as exc:
            exit_code.append(exc.code)

    thread = threading.Thread(target=run, name=thread_name, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + start_timeout
        while not server.started:
            if not thread.is_alive():
                code = f" (exit code {exit_code[0]})" if exit_code else ""
                raise ServeRefusedError(
                    f"uvicorn died during start-up{code}; its log (level error) has the cause"
                )
            if time.monotonic() > deadline:
                raise ServeRefusedError(f"uvicorn did not start within {start_timeout:g} s")
            time.sleep(0.01)
        yield BackgroundServer(port, thread)
    finally:
        server.should_exit = True
        thread.join(20)
        sock.close()


def _cpu_latency(microseconds: int | None):
    """The opt-in PM QoS request, held (logged either way), or None."""
    if microseconds is None:
        return None
    from wosplan.runtime.latency import CpuLatencyRequest

    req = CpuLatencyRequest(microseconds)
    if req.acquire():
        log.info("holding a CPU wake-up latency request of %d us", microseconds)
        return req
    log.warning("--cpu-latency %d not applied (%s); CPUs idle as usual", microseconds, req.reason)
    return None


def serve(settings: ServerSettings, cell_path: str | Path | None = None) -> None:
    """Run the daemon until interrupted (``cell_path``: the cell file; None: ``settings.cell``, then
    the default cell). Raises :class:`ServeRefusedError` before building anything when the
    configuration is unsafe or invalid."""
    check_bind(settings)
    cell_path = settings.cell if cell_path is None else cell_path
    mqtt_options = check_mqtt(settings)
    check_physics(settings)
    pipe = configure_logging(settings.log_level)
    main = threading.current_thread() is threading.main_thread()  # (signal handlers: main only)
    previous = signal.signal(signal.SIGTERM, _terminate) if main else None
    listener = None
    try:
        listener = bind_listener(settings)  # before the cell: a port in use costs nothing
        _serve(settings, mqtt_options, cell_path, listener)
    except _TerminatedError:  # (outside uvicorn's run: what was built is stopped already)
        log.info("stopped by SIGTERM")
    finally:
        if listener is not None:
            listener.close()
        if main:
            signal.signal(signal.SIGTERM, previous)
        pipe.close()  # what is still queued is written (a blocked stderr is waited for 2 s at most)


class _TerminatedError(Exception):
    """SIGTERM: the daemon shuts down as after Ctrl-C."""


def _terminate(signum: int, frame: object) -> None:
    # with the default action the process would die where uvicorn re-raises the signal after its
    # clean shutdown, before the cell's last steps and the log's last lines
    raise _TerminatedError


def _serve(
    settings: ServerSettings,
    mqtt_options: BrokerOptions | None,
    cell_path: str | Path | None,
    listener: socket.socket,
) -> None:
    from wosplan.config import load_cell
    from wosplan.server.app import create_app
    from wosplan.service.cell import CellService
    from wosplan.service.robot import ServiceLimits

    before = set(threading.enumerate())
    bridge = connect_mqtt(settings, mqtt_options)  # before the cell: a refusal costs nothing
    try:
        cell_cfg = load_cell(cell_path)
        cell = CellService(
            cell_cfg,
            clock_mode=settings.clock,
            gui=settings.gui,
            limits=ServiceLimits(
                max_waypoints=settings.max_waypoints,
                qp_solver=settings.qp_solver,
                stream_timing=settings.stream_timing,
            ),
            rt_priority=settings.rt_priority,
            physics=settings.physics,
        )
    except BaseException:
        if bridge is not None:
            bridge.close()
        raise
    try:
        app = create_app(
            cell,
            token=settings.token,
            max_body_bytes=settings.max_body_bytes,
            max_ws_connections=settings.max_ws_connections,
            max_state_frames=settings.max_state_frames,
            allow_origins=settings.allow_origins,
            owns_cell=True,
            start_paused=settings.clock == "lockstep",
        )
        if bridge is not None:
            from wosplan.server.mqtt import install

            install(app, bridge)
        server = uvicorn.Server(uvicorn_config(app, settings))
        # start-up is done (the protocol modules uvicorn imports on load included): its objects out
        # of every later collection's walk (wosplan.runtime.heap)
        server.config.load()
        heap = freeze_startup_heap()
        log.info(
            "start-up heap frozen: %d objects (the full collection before it: %.1f ms, %d freed)",
            heap.frozen, heap.pause_s * 1e3, heap.collected,
        )  # fmt: skip
        latency = _cpu_latency(settings.cpu_latency)
        _raise_event_loop(settings)  # this thread runs the event loop
        log.info("listening on %s (WebSocket %s/v1/ws)", *_urls(listener))
        try:
            # uvicorn re-raises Ctrl-C and SIGTERM after its clean shutdown
            with contextlib.suppress(KeyboardInterrupt, _TerminatedError):
                server.run(sockets=[listener])
        finally:
            if latency is not None:
                latency.release()
    finally:
        cell.stop()  # idempotent: a no-op when the lifespan already stopped it
        if bridge is not None:
            bridge.close()  # idempotent: a no-op when the lifespan already stopped it
    stray = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    # AnyIO's idle worker threads (static files, /docs) are told to end when the event loop's
    # main task does, and may still be on their way out: a moment for each
    deadline = time.monotonic() + STRAY_WAIT_S
    for t in stray:
        t.join(max(0.0, deadline - time.monotonic()))
    stray = [t for t in stray if t.is_alive()]
    if stray:
        log.warning("threads left after shutdown: %s", ", ".join(t.name for t in stray))
    else:
        log.info("shutdown complete: dispatchers stopped, pybullet closed, no thread left")
