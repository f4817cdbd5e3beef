"""The pybullet world shared by all robots of a cell.

One pybullet client (DIRECT by default, GUI on request) with gravity, a ground plane and every
robot of the cell at its base pose. The client is not thread-safe: every pybullet call goes through
:attr:`SimWorld.lock`. Physics advances only by :meth:`SimWorld.step` (fixed step ``physics_dt``),
which first runs the registered step hooks (drivers that act at the physics rate, e.g. the torque
PID). In real time a physics thread ``wosplan-physics`` steps at ``1/physics_dt`` with absolute
deadlines; in lockstep the :class:`~wosplan.runtime.lockstep.LockstepRunner` steps it instead.

example-robot-data URDFs name their meshes ``package://example-robot-data/robots/...``, which
pybullet cannot resolve (it then loads links without collision shapes). Each URDF is therefore
rewritten to a temporary copy with absolute mesh paths before loading.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data

from wosplan.config.schema import CellConfig, RobotConfig
from wosplan.config.urdf import package_share_dir
from wosplan.dispatch.clock import Clock, RealtimeClock
from wosplan.dispatch.threads import join_thread
from wosplan.errors import ConfigError, DriverError
from wosplan.kinematics.model import RobotModel

__all__ = ["SimWorld", "rewrite_urdf_meshes"]

StepHook = Callable[[], None]

_FILENAME = re.compile(r'filename="([^"]+)"')
_ERD_PREFIX = "package://example-robot-data/robots/"
PHYSICS_MAX_LAG = 50  # steps behind the robot clock before the thread drops steps
PHYSICS_SPIN_MARGIN = 0.0
"""[s] spun before each physics deadline in real time: none. Physics only has to keep pace on
average (absolute deadlines make up for a late wake-up at the next step), and every core-second
it does not spin is left to the dispatchers and the planner."""


def rewrite_urdf_meshes(urdf: Path, out_dir: Path, name: str) -> Path:
    """Copy ``urdf`` to ``out_dir/name.urdf`` with every mesh ``filename`` made an absolute path.

    ``package://example-robot-data/robots/X`` becomes the installed ``robots/X``; relative paths are
    taken from the URDF's own folder.
    """
    text = urdf.read_text()
    base = urdf.parent

    def fix(m: re.Match[str]) -> str:
        fn = m.group(1)
        if fn.startswith(_ERD_PREFIX):
            path = package_share_dir() / fn[len(_ERD_PREFIX):]
        elif fn.startswith("file://"):
            path = Path(fn[len("file://"):])
        elif "://" in fn:
            return m.group(0)
        else:
            path = Path(fn) if os.path.isabs(fn) else base / fn
        return f'filename="{path}"'

    out = out_dir / f"{name}.urdf"
    out.write_text(_FILENAME.sub(fix, text))
    return out


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence pybullet's C-level stdout chatter (URDF warnings) while loading."""
    try:
        sys.stdout.flush()
        fd = os.dup(1)
    except (OSError, ValueError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)
        os.close(devnull)


class SimWorld:
    """One pybullet client holding all robots of ``cell``.

    Args:
        cell: the cell config (``physics_dt``, ``gravity``, robots with base poses).
        gui: open the pybullet GUI instead of DIRECT mode.
        clock: robot clock; in real time it paces the physics thread.

    Attributes:
        lock: re-entrant lock around every pybullet call. client_id: the pybullet client.
        physics_dt: physics step [s]. steps: physics steps taken. models: a RobotModel per robot
            (for the world's own use; drivers build their own per thread). gui: the GUI is open
            (visual shapes are loaded only then). hook_errors: exceptions raised by step hooks
            (counted, not raised). missed_steps: real-time steps dropped because the physics thread
            fell too far behind.
    """

    def __init__(self, cell: CellConfig, *, gui: bool = False, clock: Clock | None = None) -> None:
        if not (0.0 < cell.physics_dt <= 0.001 + 1e-12):
            raise ConfigError(
                f"physics_dt must be in (0, 0.001] s, got {cell.physics_dt}", field="physics_dt",
                value=cell.physics_dt,
            )
        self.cell = cell
        self.gui = gui
        self.physics_dt = float(cell.physics_dt)
        self.clock = clock
        self.lock = threading.RLock()
        self.steps = 0
        self.hook_errors = 0
        self.missed_steps = 0
        self._hooks: list[StepHook] = []
        self._post_hooks: list[StepHook] = []
        self._bodies: dict[str, int] = {}
        self._joints: dict[str, dict[str, int]] = {}
        self._arm: dict[str, list[int]] = {}
        self.models: dict[str, RobotModel] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        #: opt-in SCHED_FIFO priority of the physics thread (set by the runtime), None: normal
        self.rt_priority: int | None = None
        self._tmp = Path(tempfile.mkdtemp(prefix="wosplan-urdf-"))
        self._closed = False
        try:
            with _quiet():
                self.client_id = p.connect(p.GUI if gui else p.DIRECT)
            if self.client_id < 0:
                raise DriverError("cannot connect to the pybullet physics server", gui=gui)
            cid = self.client_id
            p.setGravity(0.0, 0.0, cell.gravity, physicsClientId=cid)
            p.setTimeStep(self.physics_dt, physicsClientId=cid)
            p.setPhysicsEngineParameter(numSubSteps=0, physicsClientId=cid)
            p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
            with _quiet():
                self.plane = p.loadURDF("plane.urdf", physicsClientId=cid)
            for cfg in cell.robots:
                self._load(cfg)
        except p.error as exc:
            self.close()
            raise DriverError(f"pybullet failed while building the world: {exc}") from exc
        except BaseException:
            self.close()
            raise

    # -- construction ---------------------------------------------------------------------------
    def _load(self, cfg: RobotConfig) -> None:
        cid = self.client_id
        model = RobotModel(cfg)
        self.models[cfg.id] = model
        urdf = rewrite_urdf_meshes(model.urdf_path, self._tmp, cfg.id)
        pose = np.asarray(cfg.base_pose, dtype=float)
        orn = p.getQuaternionFromEuler(pose[3:6].tolist())
        flags = p.URDF_USE_INERTIA_FROM_FILE
        if not self.gui:
            # nothing renders in DIRECT mode: parsing the visual meshes took ~1 s of each start
            flags |= p.URDF_IGNORE_VISUAL_SHAPES
        with _quiet():
            body = p.loadURDF(
                str(urdf), pose[:3].tolist(), orn, useFixedBase=True, flags=flags, physicsClientId=cid,
            )
        self._bodies[cfg.id] = body
        names: dict[str, int] = {}
        for j in range(p.getNumJoints(body, physicsClientId=cid)):
            info = p.getJointInfo(body, j, physicsClientId=cid)
            names[info[1].decode()] = j
        missing = [n for n in cfg.joint_names if n not in names]
        if missing:
            raise ConfigError(
                f"robot {cfg.id!r}: joints {missing} not found by pybullet", field="joint_names"
            )
        self._joints[cfg.id] = names
        self._arm[cfg.id] = [names[n] for n in cfg.joint_names]
        for link in range(-1, p.getNumJoints(body, physicsClientId=cid)):
            p.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
        for idx, q in zip(self._arm[cfg.id], np.asarray(cfg.home, dtype=float), strict=True):
            p.resetJointState(body, idx, float(q), 0.0, physicsClientId=cid)

    # -- lookups --------------------------------------------------------------------------------
    def body_of(self, robot_id: str) -> int:
        """pybullet body id of a robot."""
        return self._bodies[robot_id]

    def joint_indices(self, robot_id: str) -> list[int]:
        """pybullet joint indices of the arm joints, in the config's ``joint_names`` order."""
        return list(self._arm[robot_id])

    def joint_index(self, robot_id: str, joint_name: str) -> int:
        """pybullet index of any joint of a robot by URDF name (finger joints, ...)."""
        return self._joints[robot_id][joint_name]

    # -- stepping -------------------------------------------------------------------------------
    def add_step_hook(self, fn: StepHook, *, first: bool = False) -> None:
        """Run ``fn()`` before every physics step, with :attr:`lock` held (physics thread); after the
        hooks registered before it, or (``first``) before all of them."""
        with self.lock:
            self._hooks = [fn, *self._hooks] if first else [*self._hooks, fn]

    def add_post_step_hook(self, fn: StepHook) -> None:
        """Run ``fn()`` after every physics step, with :attr:`lock` held (e.g. sampling the state)."""
        with self.lock:
            self._post_hooks = [*self._post_hooks, fn]

    def remove_step_hook(self, fn: StepHook) -> None:
        """Unregister ``fn`` as a pre- or post-step hook."""
        with self.lock:
            self._hooks = [h for h in self._hooks if h is not fn]
            self._post_hooks = [h for h in self._post_hooks if h is not fn]

    def step(self) -> None:
        """Run the step hooks, one physics step of ``physics_dt``, then the post-step hooks.

        Raises:
            DriverError: pybullet failed (for example the client is disconnected).
        """
        with self.lock:
            for hook in self._hooks:
                try:
                    hook()
                except Exception:  # a hook's failure is the hook's driver's business
                    self.hook_errors += 1
            try:
                p.stepSimulation(physicsClientId=self.client_id)
            except p.error as exc:
                raise DriverError(f"pybullet step failed: {exc}") from exc
            self.steps += 1
            for hook in self._post_hooks:
                try:
                    hook()
                except Exception:
                    self.hook_errors += 1

    @property
    def connected(self) -> bool:
        if self._closed:
            return False
        with self.lock:
            try:
                return bool(p.isConnected(physicsClientId=self.client_id))
            except p.error:
                return False

    # -- real-time physics thread ---------------------------------------------------------------
    def start(self) -> None:
        """Start the real-time physics thread ``wosplan-physics`` (needs a real-time clock)."""
        if self.clock is None or self.clock.is_lockstep:
            raise ConfigError("the physics thread needs a real-time clock; lockstep uses LockstepRunner",
                              field="clock")
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="wosplan-physics", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> bool:
        """Stop the physics thread; returns whether it ended within ``timeout`` [s]."""
        self._stop.set()
        if not join_thread(self._thread, timeout):
            return False
        self._thread = None
        return True

    def _run(self) -> None:
        if self.rt_priority is not None:
            from wosplan.dispatch.priority import apply_realtime_priority

            apply_realtime_priority(self.rt_priority, "physics thread")
        clock: RealtimeClock = self.clock  # type: ignore[assignment]  # checked in start()
        dt = self.physics_dt
        stop = self._stop
        i = math.ceil(clock.now() / dt)
        while not stop.is_set():
            deadline = i * dt
            if not clock.sleep_until(deadline, PHYSICS_SPIN_MARGIN, stop):
                break
            try:
                self.step()
            except DriverError:
                break  # the simulator is gone: drivers fault on their next read/write
            i += 1
            # Late (load, GIL): the next deadlines are already past, so sleep_until returns at once
            # and the loop catches up step by step, keeping simulated time on the robot clock (a
            # simulator that silently falls behind shows up as tracking error). Only when hopelessly
            # behind does it drop steps, and count them.
            behind = int((clock.now() - i * dt) / dt)
            if behind > PHYSICS_MAX_LAG:
                self.missed_steps += behind
                i += behind

    # -- shutdown -------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the physics thread, disconnect pybullet and delete the temporary URDFs (idempotent)."""
        self.stop()
        with self.lock:
            if not self._closed:
                self._closed = True
                cid = getattr(self, "client_id", -1)
                if cid >= 0:
                    with contextlib.suppress(p.error):
                        p.disconnect(physicsClientId=cid)
        shutil.rmtree(self._tmp, ignore_errors=True)
