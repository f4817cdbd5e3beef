"""The driver-family registry: which family builds each ``[driver] kind`` of a robot file.

A family (:class:`wosplan.dispatch.driver.DriverFamily`) is registered by name, either

* by a third-party package, through the entry-point group ``wosplan.driver_families``
  (``[project.entry-points."wosplan.driver_families"] myarm = "mypkg.family:MyArmFamily"``), found
  with :mod:`importlib.metadata` the first time a kind is looked up, or
* in code, by :func:`register_family` (before the robot files that use it are loaded).

wosplan's own families are entries of :data:`BUILTIN_FAMILIES`, loaded the same way. The registry
stores family objects and asks them only for ``name``, ``kinds`` and, while a robot file is loaded,
``driver_config``: it imports no driver code of its own, so the config layer stays below the
drivers.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import logging
import threading
from typing import Any

from wosplan.errors import ConfigError

__all__ = [
    "BUILTIN_FAMILIES",
    "ENTRY_POINT_GROUP",
    "KNOWN_PLUGINS",
    "families",
    "family_for_kind",
    "rediscover_families",
    "register_family",
    "registered_kinds",
    "unregister_family",
]

log = logging.getLogger("wosplan.config")

ENTRY_POINT_GROUP = "wosplan.driver_families"

BUILTIN_FAMILIES: dict[str, str] = {
    "pybullet": "wosplan.drivers.family:PybulletFamily",
    "libfranka": "wosplan.drivers.libfranka.family:LibfrankaFamily",
}
"""wosplan's own families: name -> ``module:attribute`` of a DriverFamily subclass or instance."""

KNOWN_PLUGINS: dict[str, str] = {
    "libfranka": "pip install 'wosplan[franka]'",
}
"""Kinds of families that ship separately or need an extra: kind -> how to get them (named in the
error when such a kind is not registered)."""

_lock = threading.RLock()
_families: dict[str, Any] = {}
_kinds: dict[str, str] = {}  # kind -> family name
_load_errors: dict[str, str] = {}  # family name -> why its entry point did not load
_discovered = False


def _instance(obj: Any) -> Any:
    return obj() if isinstance(obj, type) else obj


def _add(family: Any, replace: bool) -> None:
    name = getattr(family, "name", None)
    kinds = tuple(getattr(family, "kinds", ()))
    if not isinstance(name, str) or not name or not kinds or not all(isinstance(k, str) and k for k in kinds):
        raise ConfigError(
            f"a driver family needs a non-empty name and kinds, got name={name!r} kinds={kinds!r}",
            field="driver.family", value=repr(family),
        )
    if name in _families and not replace:
        raise ConfigError(f"driver family {name!r} is registered already", field="driver.family", value=name)
    for k in kinds:
        owner = _kinds.get(k)
        if owner is not None and owner != name and not replace:
            raise ConfigError(
                f"driver kind {k!r} of family {name!r} is claimed by family {owner!r} already",
                field="driver.kind", value=k,
            )
    if name in _families:
        for k in [k for k, owner in _kinds.items() if owner == name]:
            del _kinds[k]
    _families[name] = family
    for k in kinds:
        _kinds[k] = name


def _discover() -> None:
    """Load the built-in families and the entry points, once."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    sources: list[tuple[str, str, Any]] = [(n, ref, None) for n, ref in BUILTIN_FAMILIES.items()]
    try:
        eps = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
    except Exception as exc:  # broken metadata must not hide the built-in families
        log.warning("cannot list the %s entry points: %s", ENTRY_POINT_GROUP, exc)
        eps = ()
    sources.extend((ep.name, ep.value, ep) for ep in eps)
    for name, ref, ep in sources:
        if name in _families:
            continue  # registered in code first: that one wins
        try:
            if ep is not None:
                obj = ep.load()
            else:
                module, _, attr = ref.partition(":")
                obj = getattr(importlib.import_module(module), attr)
            _add(_instance(obj), replace=False)
        except Exception as exc:  # a broken plug-in must not stop the others
            _load_errors[name] = f"{type(exc).__name__}: {exc}"
            log.warning("driver family %s (%s) did not load: %s", name, ref, exc)


def register_family(family: Any, *, replace: bool = False) -> Any:
    """Register a driver family (a DriverFamily instance or subclass) for its ``kinds``.

    replace: replace a family of the same name (and take over kinds it claims). Returns the
    registered instance.

    Raises:
        ConfigError: no name or kinds, the name is taken, or a kind belongs to another family.
    """
    fam = _instance(family)
    with _lock:
        _discover()
        _add(fam, replace)
    return fam


def unregister_family(name: str) -> None:
    """Remove a family and its kinds (for tests and plug-in reloads; unknown names are ignored)."""
    with _lock:
        _families.pop(name, None)
        for k in [k for k, owner in _kinds.items() if owner == name]:
            del _kinds[k]


def rediscover_families() -> None:
    """Look the built-in families and the entry points up again (after a plug-in was installed
    into a running interpreter): the ones not registered yet are added."""
    global _discovered
    with _lock:
        _discovered = False
        _load_errors.clear()
        _discover()


def families() -> dict[str, Any]:
    """The registered families by name."""
    with _lock:
        _discover()
        return dict(_families)


def registered_kinds() -> dict[str, str]:
    """Every registered ``[driver] kind`` and the name of the family that builds it."""
    with _lock:
        _discover()
        return dict(_kinds)


def family_for_kind(kind: str) -> Any:
    """The family that builds ``kind``.

    Raises:
        ConfigError: no family builds it; the message lists the registered kinds, says how to get
            a known plug-in's kind, and why a family that failed to load did.
    """
    with _lock:
        _discover()
        name = _kinds.get(kind)
        if name is not None:
            return _families[name]
        kinds = sorted(_kinds)
        errors = dict(_load_errors)
    msg = f"unknown driver kind {kind!r}; the registered kinds are {kinds}"
    hint = KNOWN_PLUGINS.get(kind)
    if hint is not None:
        msg += f"; kind {kind!r} needs its driver family installed: {hint}"
    if errors:
        msg += "; families that failed to load: " + "; ".join(f"{n} ({e})" for n, e in sorted(errors.items()))
    raise ConfigError(msg, field="driver.kind", value=kind, kinds=kinds, install=hint)
