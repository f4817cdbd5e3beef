"""The composition root: build a cell from its config, with a driver family per ``[driver] kind``.

A new driver family implements :class:`DriverFamily` (and its :class:`DriverGroup`) and registers
with :func:`register_family` or the entry-point group ``wosplan.driver_families``; nothing in
dispatch, the service or the server changes.
"""

from wosplan.config.families import (
    ENTRY_POINT_GROUP,
    families,
    family_for_kind,
    rediscover_families,
    register_family,
    registered_kinds,
    unregister_family,
)
from wosplan.dispatch.driver import Driver, DriverFamily, DriverGroup, FamilyContext, Gripper
from wosplan.drivers.family import PhysicsMode, resolve_physics
from wosplan.runtime.cell import DEFAULT_SWITCH_INTERVAL, CellEventFn, CellRuntime, SimRuntime
from wosplan.runtime.heap import FrozenHeap, GcPauses, freeze_startup_heap
from wosplan.runtime.latency import CpuLatencyRequest
from wosplan.runtime.lockstep import LockstepRunner

__all__ = [
    "DEFAULT_SWITCH_INTERVAL",
    "ENTRY_POINT_GROUP",
    "CellEventFn",
    "CellRuntime",
    "CpuLatencyRequest",
    "Driver",
    "DriverFamily",
    "DriverGroup",
    "FamilyContext",
    "FrozenHeap",
    "GcPauses",
    "Gripper",
    "LockstepRunner",
    "PhysicsMode",
    "SimRuntime",
    "families",
    "family_for_kind",
    "freeze_startup_heap",
    "rediscover_families",
    "register_family",
    "registered_kinds",
    "resolve_physics",
    "unregister_family",
]

