"""Finding URDF files: inside installed packages (example-robot-data) or on disk."""

from __future__ import annotations

import importlib.metadata
from functools import lru_cache
from pathlib import Path

from wosplan.config.schema import UrdfSource
from wosplan.errors import ConfigError

__all__ = ["package_share_dir", "resolve_urdf"]

_ERD = "example-robot-data"


@lru_cache(maxsize=8)
def package_share_dir(package: str = _ERD) -> Path:
    """The ``robots`` folder of an installed example-robot-data (it ships data only, no module).

    Found through the distribution's file list, so it works for any install prefix.
    """
    try:
        dist = importlib.metadata.distribution(package)
    except importlib.metadata.PackageNotFoundError as exc:
        raise ConfigError(
            f"package {package!r} is not installed; pip install {package}", field="urdf"
        ) from exc
    for f in dist.files or ():
        parts = Path(str(f)).parts
        if "robots" in parts and str(f).endswith(".urdf"):
            idx = parts.index("robots")
            return Path(dist.locate_file(Path(*parts[: idx + 1]))).resolve()
    raise ConfigError(f"package {package!r} ships no robots/ folder with URDFs", field="urdf")


def resolve_urdf(source: UrdfSource, base_dir: Path | None = None) -> Path:
    """Absolute path of the URDF that ``source`` names.

    base_dir: folder that relative file paths are taken from (the config file's folder).
    """
    if source.package is None:
        path = Path(source.path)
        if not path.is_absolute():
            path = (base_dir or Path.cwd()) / path
    elif source.package == _ERD:
        path = package_share_dir(_ERD) / source.path
    else:
        raise ConfigError(
            f"urdf.package {source.package!r} is not supported; use {_ERD!r} or a file path",
            field="urdf.package",
        )
    if not path.is_file():
        raise ConfigError(f"URDF not found: {path}", field="urdf.path")
    return path.resolve()
