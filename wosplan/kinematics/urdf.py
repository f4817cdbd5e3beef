"""Finding URDF files, re-exported: it lives with the config loader (:mod:`wosplan.config.urdf`),
which checks every robot file's URDF, so the config layer needs no kinematics."""

from wosplan.config.urdf import package_share_dir, resolve_urdf

__all__ = ["package_share_dir", "resolve_urdf"]
