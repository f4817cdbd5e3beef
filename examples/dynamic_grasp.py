#!/usr/bin/env python3
"""Interruptible low-rate replanning (paper Section IV-C, Fig. 7 and 8): grasp a moving object.

A 4 cm cube rides on a mobile base in front of the FR3. The base moves along -x, reverses, moves
along +x and stops. A perception stand-in observes the cube's position at 1 Hz with Gaussian noise
(it reads the simulator; in the paper, two depth cameras and a detector). Each observation issues
ONE single-waypoint ``rt-move-cartesian`` of 1.5 s to a point above the cube, which preempts the
previous one after 1 s: the arm always heads for the newest target, and the daemon keeps position,
velocity and acceleration continuous at each switch. Once two consecutive observations are less
than 2 mm apart, the client descends, closes the gripper and returns home with the cube.

Plots the EE x (and z) against time with every plan's segment, like the bottom row of Fig. 8, and
reports the time from the base's stop to the grasp and whether the grasp held.

Sanity bounds (exit code 1 when one fails): the gripper reports ``grasped``; the cube came home
with the hand (>= 10 cm above the base); the arm was tracking (every plan but the last preempted);
stop-to-grasp within 6 s.

The cube and its base live in the simulated world, which only an in-process daemon offers:

    python examples/dynamic_grasp.py                    # embedded lockstep daemon (required)
    python examples/dynamic_grasp.py --clock realtime   # the same in wall-clock time
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _extras  # noqa: F401  (exits 2 naming the extra to install when matplotlib or httpx is missing)
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pybullet as p
from _client import Check, ClientFK, WosplanClient, add_common_args, finish, session

NAME = "dynamic_grasp"
ROBOT = "fr3"
PERIOD = 1.0  # [s] between observations (≈ 1 Hz perception)
MOVE = 1.5  # [s] duration of each single-waypoint move
STILL = 0.002  # [m] consecutive observations closer than this: the object has stopped
NOISE = 0.0003  # [m] standard deviation of each observed coordinate
HOVER = 0.12  # [m] above the grasp height while tracking
CUBE = 0.04  # [m] edge; 50 g, friction 1
BASE_HALF = (0.12, 0.09, 0.03)  # [m] half extents of the mobile base (a platform held off the floor)
BASE_Z = 0.06  # [m] height of the base's centre: its top is at 0.09 m
BASE_Y = 0.0
STOP_TO_GRASP_MAX = 6.0  # [s]
LIFTED_MIN = 0.10  # [m] the cube above the base top when home


def base_profile(scale: float) -> list[tuple[float, float]]:
    """Knots ``(t [s], x [m])`` of the base: move -x, pause (reverse), move +x, stop."""
    return [(0.0, 0.56), (4.0 * scale, 0.40), (4.6 * scale, 0.40), (7.6 * scale, 0.50)]


def base_x(knots: list[tuple[float, float]], t: float) -> float:
    """Base x at time ``t`` [s]: min-jerk blends between the knots (smooth start and stop)."""
    if t <= knots[0][0]:
        return knots[0][1]
    for (t0, x0), (t1, x1) in itertools.pairwise(knots):
        if t <= t1:
            s = (t - t0) / (t1 - t0)
            return x0 + (x1 - x0) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return knots[-1][1]


class Scene:
    """The mobile base and the cube in the embedded daemon's pybullet world.

    The base is a dynamic platform pulled along x by a fixed constraint to the world whose pivot a
    physics step hook moves (simulated time, every physics step); the cube rests on it by friction.
    """

    def __init__(self, daemon: Any, knots: list[tuple[float, float]], t0: float) -> None:
        self.world = daemon.cell.runtime.world
        self.knots, self.t0 = knots, t0
        w, cid = self.world, self.world.client_id
        with w.lock:
            x0 = knots[0][1]
            base_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=BASE_HALF, physicsClientId=cid)
            base_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=BASE_HALF, rgbaColor=[0.3, 0.3, 0.8, 1],
                                           physicsClientId=cid)
            self.base = p.createMultiBody(5.0, base_shape, base_vis, basePosition=[x0, BASE_Y, BASE_Z],
                                          physicsClientId=cid)
            self.pin = p.createConstraint(self.base, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                          [x0, BASE_Y, BASE_Z], physicsClientId=cid)
            p.changeConstraint(self.pin, maxForce=5000, physicsClientId=cid)
            cube_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[CUBE / 2] * 3, physicsClientId=cid)
            cube_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[CUBE / 2] * 3, rgbaColor=[1, 0.5, 0, 1],
                                           physicsClientId=cid)
            self.cube = p.createMultiBody(0.05, cube_shape, cube_vis,
                                          basePosition=[x0, BASE_Y, BASE_Z + BASE_HALF[2] + CUBE / 2],
                                          physicsClientId=cid)
            for body in (self.base, self.cube):
                p.changeDynamics(body, -1, lateralFriction=1.0, physicsClientId=cid)
        w.add_step_hook(self._step)

    def _step(self) -> None:  # physics thread, world.lock held
        x = base_x(self.knots, self.world.clock.now() - self.t0)
        p.changeConstraint(self.pin, [x, BASE_Y, BASE_Z], maxForce=5000, physicsClientId=self.world.client_id)

    @property
    def stop_time(self) -> float:
        """Robot-clock time at which the base stops."""
        return self.t0 + self.knots[-1][0]

    def cube_position(self) -> np.ndarray:
        with self.world.lock:
            pos = p.getBasePositionAndOrientation(self.cube, physicsClientId=self.world.client_id)[0]
        return np.array(pos)

    def base_top(self) -> float:
        with self.world.lock:
            z = p.getBasePositionAndOrientation(self.base, physicsClientId=self.world.client_id)[0][2]
        return float(z) + BASE_HALF[2]

    def close(self) -> None:
        self.world.remove_step_hook(self._step)


@dataclass
class Observation:
    """What the perception stand-in saw: robot-clock time, noisy position, true position."""

    t: float
    seen: np.ndarray
    true: np.ndarray


@dataclass
class Run:
    """Everything the grasp did, for the plot and the report."""

    observations: list[Observation] = field(default_factory=list)
    plans: list[dict[str, Any]] = field(default_factory=list)  # move answers + their target
    grasp_time: float = math.nan
    grasped: bool = False
    lifted: float = math.nan
    statuses: list[str] = field(default_factory=list)


def grasp(client: WosplanClient, scene: Scene, rng: np.random.Generator, max_obs: int) -> Run:
    """Track at 1 Hz with preempting single-waypoint moves; grasp when the cube is still; go home."""
    run = Run()
    home = client.state(ROBOT)["pose"]
    rpy = home[3:]  # tool pointing down
    client.gripper(ROBOT, "open")

    def above(pos: np.ndarray, dz: float) -> list[float]:
        return [float(pos[0]), float(pos[1]), float(pos[2]) - CUBE / 2 + 0.008 + dz, *rpy]

    prev: np.ndarray | None = None
    t_next = client.now()
    for _ in range(max_obs):
        client.wait_until(t_next)
        true = scene.cube_position()
        obs = Observation(client.now(), true + rng.normal(0.0, NOISE, 3), true)
        run.observations.append(obs)
        if prev is not None and np.linalg.norm(obs.seen - prev) < STILL:
            break
        prev = obs.seen
        ans = client.move_cartesian(ROBOT, [(above(obs.seen, HOVER), MOVE)], "stretch")
        run.plans.append({**ans, "target": above(obs.seen, HOVER)})
        t_next = obs.t + PERIOD
    else:
        return run  # the cube never stopped within max_obs observations
    # still: descend onto it (through the point above it), close, lift, go home
    down = client.move_cartesian(
        ROBOT, [(above(obs.seen, HOVER), 0.5), (above(obs.seen, 0.0), 1.0)], "stretch"
    )
    run.plans.append({**down, "target": above(obs.seen, 0.0)})
    client.finish_motion(ROBOT, down, settle=0.05)
    closed = client.gripper(ROBOT, "close", width=0.0, force=20.0)
    run.grasp_time = client.now()
    run.grasped = bool(closed["grasped"])
    lift = client.move_cartesian(ROBOT, [(above(obs.seen, HOVER), 1.0), (home, 1.5)], "stretch")
    run.plans.append({**lift, "target": home})
    client.finish_motion(ROBOT, lift, settle=0.3)
    run.lifted = float(scene.cube_position()[2] - CUBE / 2 - scene.base_top())
    run.grasped = run.grasped and bool(client.state(ROBOT)["gripper"]["grasped"])
    run.statuses = [client.motion(ROBOT, a["motion_id"])["status"] for a in run.plans]
    return run


def plot(client: WosplanClient, scene: Scene, run: Run, t_begin: float, path: Path) -> None:
    """Fig. 8 (bottom) style: EE x and z against time, executed and planned, with each plan."""
    fk = ClientFK(ROBOT)  # client-side FK, for the plot only
    tr = client.trace(ROBOT, last=client.now() - t_begin + 0.5)
    sel = tr["t"] >= t_begin
    t = tr["t"][sel]
    ref, meas = fk.positions(tr["q_ref"][sel]), fk.positions(tr["q"][sel])
    obj = np.array([base_x(scene.knots, ti - scene.t0) for ti in t])
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for ax, k, name in ((axes[0], 0, "x"), (axes[1], 2, "z")):
        ax.plot(t, meas[:, k], "r-", lw=2, label="executed (FK of measured q)")
        starts = [a["start_time"] for a in run.plans] + [t[-1]]
        for i, a in enumerate(run.plans):
            seg = (t >= starts[i]) & (t <= starts[i + 1])
            ax.plot(t[seg], ref[seg, k], "k-", lw=1, label="planned, executed part" if i == 0 else None)
            arrive = a["start_time"] + a["duration"]
            x_start = ref[np.searchsorted(t, a["start_time"]), k]
            ax.plot([a["start_time"], arrive], [x_start, a["target"][k]], "g:", lw=1,
                    label="each plan: start to target" if i == 0 else None)
            ax.plot([arrive], [a["target"][k]], "b.", ms=7, label="plan target" if i == 0 else None)
        if k == 0:
            ax.plot(t, obj, color="0.6", lw=1, label="object x (true)")
            ax.plot([o.t for o in run.observations], [o.seen[0] for o in run.observations], "x",
                    color="orange", label="observations (1 Hz, noisy)")
        ax.axvline(scene.stop_time, color="0.4", ls="--", lw=0.8)
        if math.isfinite(run.grasp_time):
            ax.axvline(run.grasp_time, color="m", ls="--", lw=0.8)
        ax.set_ylabel(f"EE {name} [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower center", ncol=3)
    axes[0].set_title(f"{ROBOT} tracking a moving object: base stops at {scene.stop_time:.2f} s (grey), "
                      f"grasp at {run.grasp_time:.2f} s (magenta)", fontsize=9)
    axes[1].set_xlabel("robot-clock time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dynamic_grasp.py", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(parser, NAME)
    parser.add_argument("--seed", type=int, default=7, help="seed of the perception noise (default 7)")
    args = parser.parse_args(argv)
    if args.url:
        print("dynamic_grasp needs the simulated world to place the moving object, which only the "
              "in-process daemon offers: run it with --embedded (the default), not --url.", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    scale = 0.7 if args.quick else 1.0  # --quick: the base runs the same course faster
    with session(args, needs_world=True) as s:
        client = s.client
        t_begin = client.now()
        scene = Scene(s.daemon, base_profile(scale), t_begin)
        try:
            run = grasp(client, scene, np.random.default_rng(args.seed), max_obs=30)
            plot(client, scene, run, t_begin, args.out / "grasp_x.png")
        finally:
            scene.close()
    stop_to_grasp = run.grasp_time - scene.stop_time
    tracking = run.statuses[: max(0, len(run.plans) - 2)]
    results = {
        "example": NAME,
        "observations": len(run.observations),
        "plans": len(run.plans),
        "stop_time_s": round(scene.stop_time, 3),
        "grasp_time_s": round(run.grasp_time, 3),
        "stop_to_grasp_s": round(stop_to_grasp, 3),
        "grasped": run.grasped,
        "lifted_m": round(run.lifted, 4),
        "figures": sorted(p.name for p in args.out.glob("*.png")),
    }
    checks = [
        Check("grasp succeeded", run.grasped, f"gripper grasped = {run.grasped}"),
        Check("cube came home with the hand", run.lifted >= LIFTED_MIN,
              f"{run.lifted:.3f} m above the base >= {LIFTED_MIN} m"),
        Check("tracking plans were preempted", bool(tracking) and all(s == "preempted" for s in tracking),
              f"{len(tracking)} tracking plans: {sorted(set(tracking))}"),
        Check("stop to grasp", 0.0 < stop_to_grasp <= STOP_TO_GRASP_MAX,
              f"{stop_to_grasp:.2f} s in (0, {STOP_TO_GRASP_MAX}] s"),
    ]
    print(f"base stopped at {scene.stop_time:.2f} s, grasp closed at {run.grasp_time:.2f} s: "
          f"stop to grasp {stop_to_grasp:.2f} s, grasped = {run.grasped}")
    return finish(results, checks, args.json)


if __name__ == "__main__":
    sys.exit(main())
