"""franka-sim, a MuJoCo server of the libfranka network protocol, run like a robot on the network.

franka-sim pins ``numpy==1.26.4`` and ``mujoco<3.3``, so it lives in a virtual environment of its
own, cached outside the repository (``$XDG_CACHE_HOME/wosplan/franka-sim-<version>``, by default
under ``~/.cache``), and runs as a separate process: the way a real FR3 is a separate machine.
:func:`ensure_venv` creates that venv once (a file lock serialises concurrent callers),
:func:`ensure_mjcf` writes the offline FR3 model (:mod:`wosplan.drivers.libfranka.mjcf`) next to
it, and :class:`FrankaSim` starts the server on one address and stops it by its pid. The server
also dies with the thread that started it (Linux's parent-death signal, :func:`die_with_parent`),
so a launcher that is killed (a test run, a bench) leaves no server behind.

libfranka's ports are fixed (robot 1337, gripper 1338; ``pylibfranka.Robot`` takes no port), so
two servers on one machine need two addresses: any of the loopback range 127.0.0.0/8 serves
(:func:`free_loopback_host` finds one whose ports are free). The server is bound to that address
only, never to all interfaces.

    python -m wosplan.drivers.libfranka.simulator            # serve on 127.0.0.1 until Ctrl+C
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import fcntl
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from wosplan.drivers.libfranka.mjcf import mjcf_key, write_mjcf

__all__ = [
    "FRANKA_SIM_VERSION",
    "GRIPPER_PORT",
    "ROBOT_PORT",
    "FrankaSim",
    "cache_dir",
    "die_with_parent",
    "ensure_mjcf",
    "ensure_venv",
    "free_loopback_host",
]

FRANKA_SIM_VERSION = "1.1.7"
"""The franka-sim release the tests and the README use (robot server version 10, the FR3's)."""
ROBOT_PORT = 1337
"""libfranka's robot command port (fixed by the protocol)."""
GRIPPER_PORT = 1338
"""libfranka's gripper command port (fixed by the protocol)."""

# The server, run by franka-sim's Python: the CLI (franka_sim.run_server) binds every interface, so
# build the server ourselves, bound to one address. SIGTERM stops it like Ctrl+C.
_SERVE = r"""
import logging, signal, sys
logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
logging.getLogger("numba").setLevel(logging.WARNING)
from franka_sim import FrankaSimServer
from franka_sim.run_server import _shutdown

def _term(*_):
    raise KeyboardInterrupt
signal.signal(signal.SIGTERM, _term)
host, gripper, limits = sys.argv[1], sys.argv[2] == "1", sys.argv[3] == "1"
held = float(sys.argv[4]) if sys.argv[4] else None
server = FrankaSimServer(
    host=host, enable_gripper=gripper, enforce_motion_limits=limits, gripper_object_width=held
)
try:
    server.start()
except KeyboardInterrupt:
    pass
finally:
    _shutdown(server)
"""


PR_SET_PDEATHSIG = 1
"""Linux ``prctl`` option: the signal a process gets when the thread that created it ends."""


def die_with_parent(sig: int = signal.SIGKILL) -> Callable[[], None] | None:
    """A ``preexec_fn`` for :class:`subprocess.Popen` after which the child gets ``sig`` when the
    calling thread ends, however it ends (SIGKILL included); None off Linux.

    The signal follows the thread, not the process: start the child from a thread that outlives it
    (the main thread does). libc's ``prctl`` is looked up here, before the fork, so the child only
    calls it.
    """
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    parent = os.getpid()

    def arm() -> None:
        if prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
        if os.getppid() != parent:  # the parent ended before the signal was armed
            os.kill(os.getpid(), sig)

    return arm


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/wosplan`` (default ``~/.cache/wosplan``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "wosplan"


@contextlib.contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


#: The file ensure_venv writes into a venv once franka-sim is installed in it.
_INSTALLED = ".installed"


def _venv(version: str, root: Path | None = None) -> Path:
    return (root or cache_dir()) / f"franka-sim-{version}"


def _venv_ready(version: str = FRANKA_SIM_VERSION, root: Path | None = None) -> bool:
    """Whether franka-sim ``version``'s venv is installed (:func:`ensure_venv` returns at once)."""
    return (_venv(version, root) / _INSTALLED).is_file()


def ensure_venv(version: str = FRANKA_SIM_VERSION, root: Path | None = None, *, quiet: bool = True) -> Path:
    """The Python of franka-sim ``version``'s own venv, created (``pip install franka-sim==version``)
    if it is not there yet; idempotent and safe to call from concurrent processes.

    Raises:
        RuntimeError: venv creation or the install failed (pip's output included).
    """
    venv = _venv(version, root)
    python = venv / "bin" / "python"
    if _venv_ready(version, root):
        return python
    with _locked(venv.with_name(venv.name + ".lock")):
        if _venv_ready(version, root):
            return python
        steps = [
            [sys.executable, "-m", "venv", "--clear", str(venv)],
            [
                str(python),
                "-m",
                "pip",
                "install",
                "--disable-pip-version-check",
                *(["-q"] if quiet else []),
                f"franka-sim=={version}",
            ],
        ]
        for cmd in steps:
            proc = subprocess.run(cmd, capture_output=quiet, text=True, check=False)
            if proc.returncode != 0:
                out = (proc.stderr or proc.stdout or "").strip()[-3000:] if quiet else ""
                raise RuntimeError(f"creating franka-sim's venv failed at {' '.join(cmd)}: {out}")
        (venv / _INSTALLED).write_text(version + "\n")
    return python


def ensure_mjcf(python: Path, root: Path | None = None) -> Path:
    """The offline FR3 MJCF, written beside franka-sim's venv by its ``python`` if missing."""
    # <cache>/franka-sim-<version>/bin/python -> <cache>/franka-sim-<version>/fr3-offline.xml (the venv's
    # own path, not the interpreter's symlink target)
    out = (Path(python).parent.parent if root is None else root) / f"fr3-offline-{mjcf_key()}.xml"
    with _locked(out.with_suffix(".lock")):
        if not out.is_file():
            tmp = out.with_name(f".{out.stem}-{os.getpid()}.xml")
            write_mjcf(tmp, python)
            tmp.replace(out)
    return out


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_loopback_host(rng: random.Random | None = None) -> str:
    """A random 127.x.y.z address whose robot and gripper ports are free (libfranka's ports are
    fixed, so concurrent servers differ by address)."""
    rng = rng or random.Random()
    for _ in range(100):
        host = f"127.{rng.randint(1, 254)}.{rng.randint(1, 254)}.{rng.randint(2, 254)}"
        if _port_free(host, ROBOT_PORT) and _port_free(host, GRIPPER_PORT):
            return host
    raise RuntimeError("no loopback address with free ports 1337 and 1338 found")


class FrankaSim:
    """One franka-sim server process on ``host`` (a loopback address by default).

    Args:
        python: franka-sim's Python (:func:`ensure_venv`). mjcf: the FR3 model (:func:`ensure_mjcf`).
        host: the address to bind (robot port 1337, gripper 1338). gripper: serve the Franka Hand.
        enforce_motion_limits: abort a motion whose commands break the FCI's joint position,
            velocity, acceleration or jerk limits, as the real robot does (franka-sim's default is
            to only log them).
        object_width: [m] a virtual object between the fingers (franka-sim's
            ``gripper_object_width``): a close stops on it and grasps it; None: an empty hand.
        log: file for the server's output (default: beside the MJCF).
        nice: niceness increment of the server process; a negative one (root only, ignored
            otherwise) gives it the CPU first on a loaded machine, as a real arm has a controller
            of its own.
    """

    def __init__(
        self,
        python: Path,
        mjcf: Path,
        host: str = "127.0.0.1",
        *,
        gripper: bool = True,
        enforce_motion_limits: bool = True,
        log: Path | None = None,
        nice: int = 0,
        object_width: float | None = None,
    ) -> None:
        self.python = Path(python)
        self.mjcf = Path(mjcf)
        self.host = host
        self.gripper = gripper
        self.enforce_motion_limits = enforce_motion_limits
        self.log = Path(log) if log is not None else self.mjcf.with_name(f"franka-sim-{host}.log")
        self.nice = nice
        self.object_width = object_width
        self.proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self, timeout: float = 120.0) -> FrankaSim:
        """Start the server and wait until it accepts a robot (and gripper) connection.

        Raises:
            RuntimeError: the server exited or was not ready within ``timeout`` s (its log's tail
                included).
        """
        if self.proc is not None and self.proc.poll() is None:
            return self
        env = dict(os.environ, FR3_MJCF=str(self.mjcf), PYTHONUNBUFFERED="1")
        env.pop("PYTHONPATH", None)
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, "w") as fh:
            self.proc = subprocess.Popen(
                [
                    str(self.python),
                    "-c",
                    _SERVE,
                    self.host,
                    "1" if self.gripper else "0",
                    "1" if self.enforce_motion_limits else "0",
                    "" if self.object_width is None else repr(float(self.object_width)),
                ],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
                preexec_fn=self._preexec(),
            )
        ready = ["Server ready for new client connection"]
        if self.gripper:
            ready.append("Gripper server listening")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            text = self.log.read_text(errors="replace")
            if all(r in text for r in ready):
                return self
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        tail = self.log.read_text(errors="replace")[-3000:]
        self.stop()
        raise RuntimeError(f"franka-sim on {self.host} did not become ready: {tail}")

    def _preexec(self) -> Callable[[], None] | None:
        """The server's ``preexec_fn``: dies with the launcher, then takes its niceness."""
        arm, nice = die_with_parent(), self.nice

        def preexec() -> None:
            if arm is not None:
                arm()
            if nice:
                with contextlib.suppress(OSError):
                    os.nice(nice)

        return preexec if arm is not None or nice else None

    def kill(self) -> None:
        """SIGKILL the server (a robot that drops off the network at once)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self, timeout: float = 20.0) -> None:
        """SIGTERM the server by its pid, SIGKILL it after ``timeout`` s (idempotent)."""
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        self.proc = None

    def __enter__(self) -> FrankaSim:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Run franka-sim (its own cached venv, an offline FR3 model).")
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    ap.add_argument("--no-gripper", action="store_true", help="do not serve the Franka Hand (port 1338)")
    ap.add_argument("--version", default=FRANKA_SIM_VERSION, help="franka-sim release")
    ap.add_argument("--prepare", action="store_true", help="only create the venv and the MJCF, then exit")
    args = ap.parse_args(argv)
    if not _venv_ready(args.version):
        print(f"franka-sim {args.version}: preparing its venv under {cache_dir()} (once) ...", flush=True)
    python = ensure_venv(args.version, quiet=False)
    mjcf = ensure_mjcf(python)
    if args.prepare:
        print(f"franka-sim ready: {python}, model {mjcf}")
        return 0
    sim = FrankaSim(python, mjcf, args.host, gripper=not args.no_gripper)

    def _term(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)  # `kill <pid>` stops the server too, like Ctrl+C
    sim.start()
    print(
        f"franka-sim serving on {args.host} (robot 1337, gripper 1338); log {sim.log}; Ctrl+C stops",
        flush=True,
    )
    try:
        while sim.proc is not None and sim.proc.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
