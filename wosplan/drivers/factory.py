"""Building a robot's simulated driver from its config."""

from __future__ import annotations

from wosplan.config.schema import RobotConfig
from wosplan.drivers.sim import PybulletDriver
from wosplan.drivers.world import SimWorld
from wosplan.errors import ConfigError

__all__ = ["create_sim_driver"]


def create_sim_driver(world: SimWorld, config: RobotConfig) -> PybulletDriver:
    """The pybullet driver that ``config.driver.kind`` names (``position``, ``velocity``, ``torque``).

    Raises:
        ConfigError: unknown kind, or a torque driver without gains.
    """
    kind = config.driver.kind
    if kind == "position":
        from wosplan.drivers.position import PositionDriver

        return PositionDriver(world, config)
    if kind == "velocity":
        from wosplan.drivers.velocity import VelocityDriver

        return VelocityDriver(world, config)
    if kind == "torque":
        from wosplan.drivers.torque import TorqueDriver

        return TorqueDriver(world, config)
    raise ConfigError(
        f"robot {config.id!r}: driver.kind {kind!r} is not one of position, velocity, torque",
        field="driver.kind",
        value=kind,
    )
