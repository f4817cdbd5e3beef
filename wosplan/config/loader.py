"""Loading and validating robot and cell config files (TOML).

A robot file (``configs/robots/*.toml``) describes one arm; a cell file (``configs/cells/*.toml``)
lists the robots one daemon serves and places them in the world. Every missing, mistyped or
inconsistent field raises :class:`~wosplan.errors.ConfigError` whose ``details.field`` names it
(``robots.fr3.limits.v_max``) and whose message says what is expected.

Shipped files are package data (``wosplan._configs``) and are found with :mod:`importlib.resources`.
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from wosplan.config.families import family_for_kind
from wosplan.config.schema import (
    MIN_FORCE,
    CellConfig,
    DriverConfig,
    GripperConfig,
    IKConfig,
    RobotConfig,
    UrdfSource,
    Workspace,
)
from wosplan.config.urdf import resolve_urdf
from wosplan.errors import ConfigError, ValidationError
from wosplan.planning.limits import JointLimits

__all__ = ["ConfigTable", "default_cell_path", "load_cell", "load_robot", "robots_dir"]

_ROBOTS_PKG = "wosplan._configs.robots"
_CELLS_PKG = "wosplan._configs.cells"
_DEFAULT_PHYSICS_DT = 0.001


def _package_dir(package: str) -> Path:
    """Filesystem folder of a data package (setuptools installs them as plain folders)."""
    folder = importlib.resources.files(package)
    if not isinstance(folder, Path):
        raise ConfigError(f"data package {package} is not on the file system ({folder!r})", field="source")
    return folder


def robots_dir() -> Path:
    """Folder of the shipped robot configs (package data ``wosplan._configs.robots``)."""
    return _package_dir(_ROBOTS_PKG)


def default_cell_path() -> Path:
    """The shipped default cell file (package data ``wosplan._configs.cells/default.toml``)."""
    return _package_dir(_CELLS_PKG) / "default.toml"


def _read_toml(path: Path, field: str) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"{field}: config file not found: {path}", field=field, file=str(path)) from exc
    except OSError as exc:
        raise ConfigError(f"{field}: cannot read {path}: {exc}", field=field, file=str(path)) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{field}: {path} is not valid TOML: {exc}", field=field, file=str(path)) from exc


class ConfigTable:
    """A TOML table being validated: typed getters that name the field in every error.

    Every key must be read (or be known): :meth:`finish` rejects unknown keys, which catches typos.
    A driver family validates its robots' ``[driver]`` table through one (``DriverFamily.driver_config``).
    """

    def __init__(self, data: Any, prefix: str, file: Path | None) -> None:
        self.prefix = prefix
        self.file = file
        if not isinstance(data, Mapping):
            raise self.error(prefix, f"expected a table, got {type(data).__name__}")
        self.data = data
        self.seen: set[str] = set()

    def field(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, field: str, message: str, **details: Any) -> ConfigError:
        where = f" (in {self.file})" if self.file else ""
        file = str(self.file) if self.file else None
        return ConfigError(f"{field}: {message}{where}", field=field, file=file, **details)

    def _get(self, key: str, required: bool) -> Any:
        self.seen.add(key)
        if key not in self.data:
            if required:
                raise self.error(self.field(key), "is required but missing")
            return None
        return self.data[key]

    def has(self, key: str) -> bool:
        return key in self.data

    def table(self, key: str, required: bool = True) -> ConfigTable | None:
        value = self._get(key, required)
        return None if value is None else ConfigTable(value, self.field(key), self.file)

    def string(self, key: str, required: bool = True, choices: tuple[str, ...] | None = None) -> str | None:
        value = self._get(key, required)
        if value is None:
            return None
        if not isinstance(value, str) or not value:
            raise self.error(self.field(key), f"expected a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(self.field(key), f"expected one of {list(choices)}, got {value!r}")
        return value

    def boolean(self, key: str, required: bool = True) -> bool | None:
        value = self._get(key, required)
        if value is None:
            return None
        if not isinstance(value, bool):
            raise self.error(self.field(key), f"expected true or false, got {value!r}")
        return value

    def raw(self, key: str, required: bool = True) -> Any:
        """The value as TOML gave it (marked as read); None when missing and not required."""
        return self._get(key, required)

    def number(
        self, key: str, required: bool = True, *, positive: bool = False, integer: bool = False
    ) -> float | None:
        value = self._get(key, required)
        if value is None:
            return None
        kind = "an integer" if integer else "a number"
        ok = isinstance(value, int) if integer else isinstance(value, int | float)
        if isinstance(value, bool) or not ok:
            raise self.error(self.field(key), f"expected {kind}, got {value!r}")
        if not math.isfinite(value):
            raise self.error(self.field(key), f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.error(self.field(key), f"expected {kind} > 0, got {value!r}")
        return value

    def strings(self, key: str, n: int | None = None, required: bool = True) -> tuple[str, ...] | None:
        value = self._get(key, required)
        if value is None:
            return None
        if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
            raise self.error(self.field(key), f"expected a non-empty list of strings, got {value!r}")
        if n is not None and len(value) != n:
            raise self.error(self.field(key), f"expected {n} names, got {len(value)}")
        if len(set(value)) != len(value):
            raise self.error(self.field(key), f"names must be unique, got {value!r}")
        return tuple(value)

    def vector(
        self, key: str, n: int, required: bool = True, *, what: str = "", positive: bool = False
    ) -> np.ndarray | None:
        value = self._get(key, required)
        if value is None:
            return None
        expect = f"a list of {n} finite numbers{what}"
        if not isinstance(value, list):
            raise self.error(self.field(key), f"expected {expect}, got {value!r}")
        if len(value) != n:
            raise self.error(self.field(key), f"expected {expect}, got {len(value)} entries", expected=n)
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise self.error(f"{self.field(key)}[{i}]", f"expected {expect}, entry {i} is {v!r}")
            if positive and v <= 0:
                raise self.error(f"{self.field(key)}[{i}]", f"expected values > 0, entry {i} is {v!r}")
        return np.array(value, dtype=float)

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            raise self.error(self.field(unknown[0]), f"unknown key; known keys here are {sorted(self.seen)}")


# -- robot files -------------------------------------------------------------------------------


def _limits(t: ConfigTable, names: tuple[str, ...]) -> JointLimits:
    n = len(names)
    per = f" (one per joint: {n})"
    q_min = t.vector("q_min", n, what=per + " [rad]")
    q_max = t.vector("q_max", n, what=per + " [rad]")
    v_max = t.vector("v_max", n, what=per + " [rad/s]", positive=True)
    a_max = t.vector("a_max", n, what=per + " [rad/s²]", positive=True)
    j_max = t.vector("j_max", n, required=False, what=per + " [rad/s³]", positive=True)
    t.finish()
    bad = np.nonzero(q_min >= q_max)[0]
    if bad.size:
        j = int(bad[0])
        raise t.error(
            t.field("q_min"),
            f"joint {names[j]}: q_min {q_min[j]} must be < q_max {q_max[j]}",
            joint=j,
            joint_name=names[j],
        )
    try:
        return JointLimits(q_min, q_max, v_max, a_max, j_max, names=names)
    except ValidationError as exc:  # pragma: no cover - checked above already
        raise t.error(t.field(str(exc.details.get("field", ""))), exc.message) from exc


def _driver(t: ConfigTable, n: int) -> DriverConfig:
    """The ``[driver]`` table: ``kind`` picks the family (:mod:`wosplan.config.families`), which
    validates the rest."""
    kind = t.string("kind")
    try:
        family = family_for_kind(kind)
    except ConfigError as exc:
        details = {k: v for k, v in exc.details.items() if k != "field"}
        raise t.error(t.field("kind"), exc.message, **details) from exc
    return family.driver_config(kind, t, n)


def _workspace(t: ConfigTable) -> Workspace:
    lower = t.vector("lower", 3, what=" [m], base frame")
    upper = t.vector("upper", 3, what=" [m], base frame")
    t.finish()
    bad = np.nonzero(lower >= upper)[0]
    if bad.size:
        i = int(bad[0])
        raise t.error(t.field("lower"), f"axis {'xyz'[i]}: lower {lower[i]} must be < upper {upper[i]}")
    return Workspace(lower=lower, upper=upper)


def _gripper(t: ConfigTable) -> GripperConfig:
    kind = t.string("kind")
    names = t.strings("joint_names")
    fmin = t.number("finger_min")
    fmax = t.number("finger_max")
    if fmin < 0 or fmin >= fmax:
        raise t.error(t.field("finger_min"), f"expected 0 <= finger_min < finger_max, got {fmin} and {fmax}")
    speed = t.number("speed", positive=True)
    force = t.number("force", positive=True)
    max_force = t.number("max_force", positive=True)
    if force > max_force:
        raise t.error(t.field("force"), f"default force {force} N exceeds max_force {max_force} N")
    min_force = t.number("min_force", required=False, positive=True)
    min_force = MIN_FORCE if min_force is None else min_force
    if min_force > force:
        raise t.error(t.field("min_force"), f"min_force {min_force} N exceeds the default force {force} N")
    t.finish()
    return GripperConfig(
        kind, names, float(fmin), float(fmax), float(speed), float(force), float(max_force), float(min_force)
    )


def _ik(t: ConfigTable | None) -> IKConfig:
    d = IKConfig()
    if t is None:
        return d

    def num(key: str, default: float, *, positive: bool = True, integer: bool = False) -> float:
        v = t.number(key, required=False, positive=positive, integer=integer)
        if v is not None and v < 0:
            raise t.error(t.field(key), f"expected a number >= 0, got {v}")
        return default if v is None else v

    out = IKConfig(
        pos_tol=float(num("pos_tol", d.pos_tol)),
        rot_tol=float(num("rot_tol", d.rot_tol)),
        max_iters=int(num("max_iters", d.max_iters, integer=True)),
        damping=float(num("damping", d.damping)),
        max_branch_jump=float(num("max_branch_jump", d.max_branch_jump)),
        nullspace_gain=float(num("nullspace_gain", d.nullspace_gain, positive=False)),
        cache_size=int(num("cache_size", d.cache_size, positive=False, integer=True)),
    )
    t.finish()
    return out


def _check_rate(t: ConfigTable, hz: float, physics_dt: float) -> None:
    steps = 1.0 / (hz * physics_dt)
    if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
        raise t.error(
            t.field("control_hz"),
            f"control period 1/{hz} s must be a whole number of physics steps of {physics_dt * 1e3:g} ms "
            f"(e.g. 100, 200, 250, 500 or 1000 Hz at 1 ms)",
            value=hz,
        )


def load_robot(
    path: Path,
    *,
    base_pose: np.ndarray | None = None,
    physics_dt: float = _DEFAULT_PHYSICS_DT,
    field_prefix: str = "robots",
) -> RobotConfig:
    """Load and validate one robot config file.

    Args:
        path: the robot's TOML file.
        base_pose: world placement ``[x, y, z, roll, pitch, yaw]`` (m, rad) overriding the file's
            ``base_pose`` (the cell file sets it).
        physics_dt: simulator step [s]; the control period must be a multiple of it.
        field_prefix: what error fields start with (``robots.<id>.``).

    Raises:
        ConfigError: ``details.field`` names the bad field.
    """
    path = Path(path)
    data = _read_toml(path, f"{field_prefix}.{path.stem}")
    rid = ConfigTable(data, f"{field_prefix}.{path.stem}", path).string("id")
    t = ConfigTable(data, f"{field_prefix}.{rid}", path)
    t.string("id")
    model = t.string("model")
    u = t.table("urdf")
    urdf = UrdfSource(package=u.string("package", required=False), path=u.string("path"))
    u.finish()
    try:
        resolve_urdf(urdf, path.parent)
    except ConfigError as exc:
        key = str(exc.details.get("field", "urdf.path")).removeprefix("urdf.")
        raise u.error(u.field(key), exc.message) from exc
    names = t.strings("joint_names")
    n = len(names)
    ee_frame = t.string("ee_frame")
    ee_parent = t.string("ee_parent", required=False)
    ee_offset = t.vector("ee_offset", 6, required=False, what=" [x, y, z, roll, pitch, yaw] (m, rad)")
    if ee_offset is not None and ee_parent is None:
        raise t.error(t.field("ee_parent"), "is required with ee_offset (the link the offset is from)")
    file_base = t.vector("base_pose", 6, required=False, what=" [x, y, z, roll, pitch, yaw] (m, rad)")
    limits = _limits(t.table("limits"), names)
    hz = float(t.number("control_hz", positive=True))
    _check_rate(t, hz, physics_dt)
    driver = _driver(t.table("driver"), n)
    home = t.vector("home", n, what=f" (one per joint: {n}) [rad]")
    outside = np.nonzero((home < limits.q_min) | (home > limits.q_max))[0]
    if outside.size:
        j = int(outside[0])
        raise t.error(
            f"{t.field('home')}[{j}]",
            f"joint {names[j]}: home {home[j]} is outside [{limits.q_min[j]}, {limits.q_max[j]}]",
            joint=j,
        )
    workspace = _workspace(t.table("workspace"))
    g = t.table("gripper", required=False)
    gripper = _gripper(g) if g is not None else None
    if gripper is not None and set(gripper.joint_names) & set(names):
        raise t.error(f"{t.field('gripper')}.joint_names", "finger joints must not be arm joints")
    degree = int(t.number("degree", required=False, positive=True, integer=True) or 5)
    ik = _ik(t.table("ik", required=False))
    t.finish()
    if base_pose is None:
        base_pose = file_base if file_base is not None else np.zeros(6)
    return RobotConfig(
        id=rid,
        model=model,
        urdf=urdf,
        base_pose=np.asarray(base_pose, dtype=float),
        ee_frame=ee_frame,
        joint_names=names,
        limits=limits,
        control_hz=hz,
        driver=driver,
        home=home,
        workspace=workspace,
        ee_parent=ee_parent,
        ee_offset=ee_offset,
        gripper=gripper,
        degree=degree,
        ik=ik,
        source=path.resolve(),
    )


# -- cell files --------------------------------------------------------------------------------


def _robot_file(name: str, cell_dir: Path) -> Path:
    """A robot file named in a cell: absolute, next to the cell, in ``../robots``, or shipped."""
    p = Path(name)
    if p.is_absolute():
        return p
    for candidate in (cell_dir / p, cell_dir.parent / "robots" / p, robots_dir() / p):
        if candidate.is_file():
            return candidate
    return cell_dir / p  # reported as not found by the reader


def load_cell(path: Path | None = None) -> CellConfig:
    """Load a cell file: the robots one daemon serves, each placed in the world.

    Args:
        path: the cell's TOML file; ``None`` loads the shipped default cell (fr3, lite6, ur5).

    Each ``[[robots]]`` entry has ``file`` (a robot TOML, relative to the cell's folder, its
    sibling ``robots/`` folder or the shipped robots) and ``base_pose`` ``[x, y, z, roll, pitch,
    yaw]`` (m, rad) in the world, which becomes the robot's ``RobotConfig.base_pose``.

    Raises:
        ConfigError: ``details.field`` names the bad field (``robots.fr3.limits.v_max``).
    """
    path = Path(path) if path is not None else default_cell_path()
    t = ConfigTable(_read_toml(path, "cell"), "", path)
    physics_dt = float(t.number("physics_dt", required=False, positive=True) or _DEFAULT_PHYSICS_DT)
    if physics_dt > _DEFAULT_PHYSICS_DT:
        raise t.error("physics_dt", f"expected a step of 1 ms or finer, got {physics_dt} s")
    g = t.number("gravity", required=False)
    gravity = -9.81 if g is None else float(g)
    entries = t._get("robots", True)
    if not isinstance(entries, list) or not entries:
        raise t.error("robots", "expected a non-empty array of [[robots]] tables with file and base_pose")
    robots: list[RobotConfig] = []
    for i, entry in enumerate(entries):
        e = ConfigTable(entry, f"robots[{i}]", path)
        file = e.string("file")
        pose = e.vector("base_pose", 6, what=" [x, y, z, roll, pitch, yaw] (m, rad), world frame")
        e.finish()
        robot = load_robot(_robot_file(file, path.parent), base_pose=pose, physics_dt=physics_dt)
        if any(r.id == robot.id for r in robots):
            raise t.error(f"robots[{i}].file", f"robot id {robot.id!r} appears twice in the cell")
        robots.append(robot)
    t.finish()
    return CellConfig(robots=tuple(robots), physics_dt=physics_dt, gravity=gravity, source=path.resolve())
