"""The wosplan command: help, robots, the bench hook, refusals, and a real serve + Ctrl-C."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from typing import Any

import httpx
import pytest

from wosplan.cli.main import build_parser, main


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert all(w in out for w in ("serve", "robots", "bench"))
    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    out = capsys.readouterr().out
    for flag in ("--cell", "--host", "--port", "--token", "--clock", "--gui", "--log-level"):
        assert flag in out


def test_robots(capsys):
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "fr3" in out and "lite6" in out and "ur5" in out
    assert main(["robots", "--cell", "/nonexistent.toml"]) == 2


def test_robots_columns_fit_the_widest_entry(capsys, tmp_path):
    from wosplan.config import robots_dir

    long_model = "Universal Robots UR5 with a rather long model name"
    robot = (robots_dir() / "ur5.toml").read_text(encoding="utf-8")
    robot = robot.replace('model = "Universal Robots UR5"', f'model = "{long_model}"', 1)
    assert long_model in robot
    (tmp_path / "ur5_long.toml").write_text(robot, encoding="utf-8")
    cell = tmp_path / "cell.toml"
    pose = "base_pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]"
    cell.write_text(
        f'[[robots]]\nfile = "ur5_long.toml"\n{pose}\n[[robots]]\nfile = "lite6.toml"\n{pose}\n',
        encoding="utf-8",
    )
    assert main(["robots", "--cell", str(cell)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and long_model in lines[1]
    # cells are parted by two spaces or more and hold no two spaces in a row
    spans = [[m.span() for m in re.finditer(r"\S+(?: \S+)*", line)] for line in lines]
    assert all(len(s) == 6 for s in spans), lines
    for col in range(6):  # each column starts under its heading; dof and hz end under it
        edge = 1 if col in (2, 3) else 0
        assert len({s[col][edge] for s in spans}) == 1, lines


def test_bench_hook(capsys):
    try:
        import wosplan.bench.cli  # noqa: F401
    except ImportError:
        assert main(["bench"]) == 2
        assert "not installed" in capsys.readouterr().err
    else:
        assert "bench" in build_parser().format_help()


def test_serve_refuses_off_loopback_without_token(capsys, monkeypatch):
    monkeypatch.delenv("WOSPLAN_TOKEN", raising=False)
    assert main(["serve", "--host", "0.0.0.0"]) == 2
    assert "token" in capsys.readouterr().err
    assert main(["serve", "--log-level", "loud", "--port", "1"]) == 2
    capsys.readouterr()
    # the physics process cannot serve a lockstep clock (which steps the world in the daemon)
    assert main(["serve", "--clock", "lockstep", "--physics", "process", "--port", "1"]) == 2
    assert "--physics thread" in capsys.readouterr().err


def test_the_cell_comes_from_wosplan_cell_unless_the_flag_names_one(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("WOSPLAN_CELL", str(tmp_path / "from-env.toml"))
    assert main(["serve", "--port", "0"]) == 2
    assert "from-env.toml" in capsys.readouterr().err
    assert main(["serve", "--port", "0", "--cell", str(tmp_path / "from-flag.toml")]) == 2
    err = capsys.readouterr().err
    assert "from-flag.toml" in err and "from-env.toml" not in err
    assert main(["robots"]) == 2 and "from-env.toml" in capsys.readouterr().err


def test_the_listening_socket_is_listening_before_anything_is_built() -> None:
    """Bound and listening at once: with SO_REUSEADDR a second daemon could otherwise bind the
    same port until the first one's uvicorn listened."""
    from wosplan.server.config import ServerSettings
    from wosplan.server.run import ServeRefusedError, bind_listener

    first = bind_listener(ServerSettings(port=0))
    try:
        port = first.getsockname()[1]
        with pytest.raises(ServeRefusedError, match=f"cannot listen on 127.0.0.1:{port}"):
            bind_listener(ServerSettings(port=port))
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # a client is taken into its backlog
    finally:
        first.close()


def test_serve_refuses_a_port_in_use_before_building_anything() -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        t0 = time.monotonic()
        proc = subprocess.run(
            [sys.executable, "-m", "wosplan.cli.main", "serve", "--port", str(port)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert f"cannot listen on 127.0.0.1:{port}" in proc.stderr and "--port" in proc.stderr
    assert "physics" not in proc.stderr and "serving robots" not in proc.stderr  # nothing was built
    assert time.monotonic() - t0 < 20


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat", encoding="ascii") as fh:
                    if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except OSError:
                continue
    return out


def _start_serve(clock: str, **popen: Any) -> tuple[subprocess.Popen, str]:
    """``wosplan serve`` on a free loopback port, without a token (``popen``: its output streams),
    once ``/healthz`` answers: the process and its URL. Killed if it does not get that far."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if k != "WOSPLAN_TOKEN"}
    cmd = [sys.executable, "-m", "wosplan.cli.main", "serve", "--port", str(port), "--clock", clock]
    proc = subprocess.Popen(cmd, env=env, **popen)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                out = proc.stdout or proc.stderr
                raise AssertionError(out.read() if out else f"wosplan serve exited with {proc.returncode}")
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    return proc, url
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline
            time.sleep(0.2)
    except BaseException:
        proc.kill()
        proc.wait(10)
        raise


@pytest.mark.parametrize(
    ("clock", "stop_signal"),
    [("lockstep", signal.SIGINT), ("realtime", signal.SIGINT), ("realtime", signal.SIGTERM)],
)
def test_serve_and_ctrl_c_shut_down_cleanly(clock, stop_signal):
    """Ctrl-C (SIGINT to the daemon) and SIGTERM (a service manager's stop) stop it cleanly, to the
    log's last line; in real time the physics process, which ignores SIGINT itself, is stopped by
    the daemon and leaves nothing behind."""
    proc, url = _start_serve(clock, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert httpx.get(f"{url}/v1/robots").status_code == 200
        # start-up froze its heap out of the collector's walks (wosplan.runtime.heap)
        metrics = httpx.get(f"{url}/metrics").text
        frozen = [ln for ln in metrics.splitlines() if ln.startswith("wosplan_gc_frozen_objects ")]
        assert len(frozen) == 1 and float(frozen[0].split()[1]) > 10_000, frozen
        children = _children(proc.pid) if os.path.isdir("/proc") else []
        if clock == "realtime" and os.path.isdir("/proc"):
            assert len(children) == 1  # the physics process
        for path in ("/ui/", "/docs"):  # (served from AnyIO's worker threads, which end with the loop)
            assert httpx.get(f"{url}{path}").status_code == 200
        proc.send_signal(stop_signal)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "Traceback" not in out
    assert "no thread left" in out, out
    assert "start-up heap frozen" in out, out
    ws = url.replace("http://", "ws://")
    assert f"listening on {url} (WebSocket {ws}/v1/ws)" in out, out  # where a client connects
    assert " INFO wosplan.server stopped" in out, out  # the lifespan's last line
    for child in children:
        assert not os.path.exists(f"/proc/{child}"), f"physics process {child} left behind"


def test_serve_flags_reach_the_settings(monkeypatch):
    """--ws-compression (and its absence) arrive in the ServerSettings that serve() runs with."""
    import wosplan.server.run as run

    seen = []
    monkeypatch.setattr(run, "serve", lambda settings, *args, **kw: seen.append(settings))
    monkeypatch.delenv("WOSPLAN_WS_COMPRESSION", raising=False)
    assert main(["serve", "--port", "1"]) == 0
    assert main(["serve", "--port", "1", "--ws-compression"]) == 0
    monkeypatch.setenv("WOSPLAN_WS_COMPRESSION", "1")
    assert main(["serve", "--port", "1"]) == 0
    assert main(["serve", "--port", "1", "--no-ws-compression"]) == 0  # the flag wins
    assert [s.ws_compression for s in seen] == [False, True, True, False]


@pytest.mark.parametrize(
    ("flag", "field", "default", "other", "bad"),
    [
        ("--qp-solver", "qp_solver", "osqp", "active-set", "simplex"),
        ("--stream-timing", "stream_timing", "grid", "paper", "sometimes"),
        ("--cpu-latency", "cpu_latency", None, 0, "-5"),
        ("--max-state-frames", "max_state_frames", 5000.0, 800.0, "0"),
    ],
)
def test_serve_flag_and_env_reach_the_settings(monkeypatch, capsys, flag, field, default, other, bad):
    """The flag wins over the env (WOSPLAN_<FIELD>), the default stands without either, and a bad
    env value (or flag value) is refused before serving, naming the variable (or the flag)."""
    import wosplan.server.run as run

    env = f"WOSPLAN_{field.upper()}"
    seen = []
    monkeypatch.setattr(run, "serve", lambda settings, *args, **kw: seen.append(settings))
    monkeypatch.delenv(env, raising=False)
    assert main(["serve", "--port", "1"]) == 0
    assert main(["serve", "--port", "1", flag, str(other)]) == 0
    monkeypatch.setenv(env, str(other))
    assert main(["serve", "--port", "1"]) == 0
    if default is not None:
        assert main(["serve", "--port", "1", flag, str(default)]) == 0
        expected = [default, other, other, default]
    else:
        expected = [default, other, other]
    assert [getattr(s, field) for s in seen] == expected
    monkeypatch.setenv(env, bad)
    capsys.readouterr()
    assert main(["serve", "--port", "1"]) != 0
    assert f"wosplan serve: invalid {env} '{bad}': " in capsys.readouterr().err
    monkeypatch.delenv(env)
    if flag == "--max-state-frames":  # (argparse refuses the others' bad values itself)
        assert main(["serve", "--port", "1", flag, bad]) != 0
        assert f"wosplan serve: invalid {flag} " in capsys.readouterr().err
    assert len(seen) == len(expected)


def test_a_daemon_whose_stderr_nobody_reads_keeps_answering():
    """A full stderr pipe (64 KiB, some 500 access-log lines) must not stop the event loop: the log's
    records wait on its queue (dropped and counted once that is full: tests/server/test_logs.py),
    and every request is still answered."""
    proc, url = _start_serve("lockstep", stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # never read
    try:
        with httpx.Client(base_url=url, timeout=5) as client:
            for _ in range(2000):  # each one logged; the pipe is full long before the end
                assert client.get("/v1/robots/nope/state").status_code == 404
            text = client.get("/metrics").text
        dropped = [ln for ln in text.splitlines() if ln.startswith("wosplan_log_records_dropped_total ")]
        assert len(dropped) == 1, text  # (0 here: 2000 lines fit the queue)
    finally:
        proc.kill()
        proc.wait(10)
        proc.stderr.close()  # type: ignore[union-attr]
