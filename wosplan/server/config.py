"""Server settings (``wosplan serve`` flags, or ``WOSPLAN_*`` environment variables)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from wosplan.server.timeouts import REQUEST_TIMEOUT_S

__all__ = ["MAX_STATE_FRAMES", "MAX_WS_CONNECTIONS", "ServerSettings", "env_var", "serve_flag"]

#: WebSockets open at once unless ``--max-ws-connections`` says otherwise.
MAX_WS_CONNECTIONS = 256
#: State frames per second all WebSocket ``state`` subscriptions together may ask for, unless
#: ``--max-state-frames`` (``WOSPLAN_MAX_STATE_FRAMES``) says otherwise (:mod:`wosplan.server.ws`).
MAX_STATE_FRAMES = 5_000


def serve_flag(field: str) -> str:
    """The ``wosplan serve`` flag of a setting (``allow_origins`` is given once per origin)."""
    return "--allow-origin" if field == "allow_origins" else f"--{field.replace('_', '-')}"


def env_var(field: str) -> str:
    """The environment variable of a setting."""
    return f"WOSPLAN_{field.upper()}"


class ServerSettings(BaseSettings):
    """What ``wosplan serve`` runs with.

    host / port: where to listen (default loopback 127.0.0.1:8080). cell: the cell TOML file
    (``--cell``, env ``WOSPLAN_CELL``; none: the embedded default cell). token: the bearer token
    (env ``WOSPLAN_TOKEN``); without one the daemon binds to loopback only. max_body_bytes: HTTP
    body and WebSocket frame cap [bytes]. max_waypoints: waypoints per request. max_ws_connections:
    WebSockets open at once (a handshake beyond it is refused). max_state_frames: state frames per
    second all WebSocket ``state`` subscriptions together may ask for (env
    ``WOSPLAN_MAX_STATE_FRAMES``; a subscribe beyond it is refused). request_timeout: seconds a
    connection has to send a whole HTTP request, from its start and after each answer; one that
    has not is closed (:mod:`wosplan.server.timeouts`). allow_origins: web origins
    (``http://host:port``) whose browser pages may send requests, besides the daemon's own pages
    (env ``WOSPLAN_ALLOW_ORIGINS`` as a JSON list; :mod:`wosplan.server.origin`). log_level: Python
    logging level name. clock: ``realtime`` or ``lockstep`` (simulated clock, starts paused).
    gui: open the pybullet GUI. rt_priority: opt-in SCHED_FIFO priority (1..99) of the dispatcher
    threads (physics one below, the event loop two below, the planning threads three below;
    Linux, needs CAP_SYS_NICE; refused → normal priority and a warning).
    cpu_latency: opt-in Linux PM QoS CPU wake-up latency [us] held while serving (0: CPUs poll
    when idle; :mod:`wosplan.runtime.latency`; needs write access to /dev/cpu_dma_latency, else a
    warning and nothing changes).
    physics: where the realtime physics runs: ``process`` (default on POSIX: pybullet in a child
    process, off the daemon's GIL) or ``thread`` (in the daemon; lockstep and the GUI always).
    ws_compression: offer permessage-deflate on the WebSocket (env ``WOSPLAN_WS_COMPRESSION``;
    default off: on loopback or a LAN, compressing and inflating every small frame costs more
    latency than it saves).
    qp_solver: what solves a joint whose plan would break a limit (env ``WOSPLAN_QP_SOLVER``):
    ``osqp`` (default) or ``active-set`` (exact too, and a little faster on binding requests).
    stream_timing: ``grid`` (default: waypoint times on control ticks, stream continuations keep
    their schedule) or ``paper`` (each request's durations count from its switch tick; env
    ``WOSPLAN_STREAM_TIMING``, the benchmarks' baseline; docs/design/streaming.md).
    mqtt: broker URL ``mqtt://HOST[:PORT]`` or ``mqtts://`` (TLS) for the MQTT bridge (env
    ``WOSPLAN_MQTT``; none: no bridge); mqtt_name: this daemon's topic level (default the host
    name); mqtt_username / mqtt_password: broker credentials; mqtt_tls, mqtt_ca_file,
    mqtt_cert_file, mqtt_key_file: TLS; mqtt_prefix: the first topic level (default ``wos``);
    mqtt_state_hz: the rate of each robot's ``state`` topic [Hz] (docs/design/mqtt.md).
    """

    model_config = SettingsConfigDict(env_prefix="WOSPLAN_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    token: str | None = None
    cell: str | None = None
    max_body_bytes: int = Field(1_000_000, gt=0)
    max_waypoints: int = Field(10_000, gt=0)
    max_ws_connections: int = Field(MAX_WS_CONNECTIONS, gt=0)
    max_state_frames: float = Field(MAX_STATE_FRAMES, gt=0, allow_inf_nan=False)
    request_timeout: float = Field(REQUEST_TIMEOUT_S, gt=0, le=3600)
    allow_origins: list[str] = Field(default_factory=list)
    log_level: str = "info"
    clock: Literal["realtime", "lockstep"] = "realtime"
    gui: bool = False
    rt_priority: int | None = Field(None, ge=1, le=99)
    cpu_latency: int | None = Field(None, ge=0, le=1_000_000)
    physics: Literal["process", "thread"] | None = None
    ws_compression: bool = False
    qp_solver: Literal["osqp", "active-set"] = "osqp"
    stream_timing: Literal["grid", "paper"] = "grid"
    mqtt: str | None = None
    mqtt_name: str | None = None
    mqtt_username: str | None = None
    mqtt_password: str | None = None
    mqtt_tls: bool = False
    mqtt_ca_file: str | None = None
    mqtt_cert_file: str | None = None
    mqtt_key_file: str | None = None
    mqtt_prefix: str = "wos"
    mqtt_state_hz: float = Field(10.0, gt=0, le=500)

    @field_validator("allow_origins")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        for origin in v:
            scheme, sep, rest = origin.partition("://")
            if scheme not in ("http", "https") or not sep or not rest or "/" in rest.rstrip("/"):
                raise ValueError(
                    f"{origin!r} is not a web origin: give scheme://host[:port], for example "
                    "http://localhost:3000"
                )
        return v
