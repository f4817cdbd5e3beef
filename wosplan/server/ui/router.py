"""The dashboard's routes: the static page at ``/ui/`` and the robot models it draws.

* ``GET /`` redirects to ``/ui/``; ``/ui/...`` serves the files in ``static/`` (the page, its
  scripts and the vendored JavaScript libraries). They hold nothing about the robots, so they need
  no token.
* ``GET /v1/ui/scene``: per robot, where its base is in the world, its URDF URL, its arm and
  finger joints and its end-effector link, so the page can place and pose every arm.
* ``GET /v1/ui/robots/{robot_id}/urdf``: the robot's URDF with every mesh ``filename`` rewritten to
  ``meshes/<n>/<name>``, relative to the URDF's own URL, so a browser loads the meshes from the
  daemon.
* ``GET /v1/ui/robots/{robot_id}/meshes/{n}/{name}``: mesh ``n`` of that URDF; nothing else on
  disk can be named.

The model routes sit under ``/v1``, so a configured token guards them like every robot route
(:mod:`wosplan.server.auth`). They are left out of ``/openapi.json``: their answers are XML and
mesh files, not the contract's JSON.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
from fastapi import APIRouter, FastAPI
from starlette.exceptions import HTTPException
from starlette.responses import FileResponse, RedirectResponse, Response
from starlette.staticfiles import StaticFiles

from wosplan.config.schema import RobotConfig
from wosplan.kinematics.urdf import package_share_dir, resolve_urdf
from wosplan.service.cell import CellService

__all__ = ["STATIC_DIR", "RobotModelFiles", "install", "model_files"]

STATIC_DIR = Path(__file__).resolve().parent / "static"

_ERD = "package://example-robot-data/robots/"
_CACHE = "private, max-age=3600"  # private: the answer may have needed a token
_MEDIA = {".dae": "model/vnd.collada+xml", ".stl": "model/stl", ".obj": "model/obj"}


@dataclass(frozen=True)
class RobotModelFiles:
    """A robot's URDF as served (mesh names rewritten) and the mesh files it names, by index."""

    urdf: bytes
    meshes: tuple[Path, ...]
    links: frozenset[str]


def _mesh_path(filename: str, base: Path) -> Path | None:
    if filename.startswith(_ERD):
        return package_share_dir() / filename[len(_ERD) :]
    if filename.startswith("file://"):
        return Path(filename[len("file://") :])
    if "://" in filename:
        return None  # another ROS package: not resolvable here
    return Path(filename) if Path(filename).is_absolute() else base / filename


def model_files(cfg: RobotConfig) -> RobotModelFiles:
    """Read ``cfg``'s URDF and rewrite its meshes to ``meshes/<n>/<file name>`` (parsed as XML)."""
    path = resolve_urdf(cfg.urdf, cfg.source.parent if cfg.source is not None else None)
    tree = ET.parse(path)
    meshes: list[Path] = []
    for mesh in tree.iter("mesh"):
        found = _mesh_path(mesh.get("filename", ""), path.parent)
        if found is None or not found.is_file():
            mesh.set("filename", "")  # the page draws the link without it
            continue
        mesh.set("filename", f"meshes/{len(meshes)}/{found.name}")
        meshes.append(found.resolve())
    links = frozenset(link.get("name", "") for link in tree.iter("link"))
    return RobotModelFiles(ET.tostring(tree.getroot(), encoding="utf-8"), tuple(meshes), links)


def _scene_entry(cfg: RobotConfig, files: RobotModelFiles) -> dict[str, Any]:
    ee_link, offset = cfg.ee_frame, None
    if cfg.ee_frame not in files.links and cfg.ee_parent is not None:
        ee_link = cfg.ee_parent
        offset = None if cfg.ee_offset is None else [float(v) for v in cfg.ee_offset]
    g = cfg.gripper
    return {
        "id": cfg.id,
        "model": cfg.model,
        "base_pose": [float(v) for v in cfg.base_pose],
        "urdf": f"/v1/ui/robots/{cfg.id}/urdf",
        "joint_names": list(cfg.joint_names),
        "ee_link": ee_link,
        "ee_offset": offset,
        "gripper_joints": list(g.joint_names) if g is not None else [],
    }


def install(app: FastAPI, cell: CellService) -> None:
    """Add the dashboard to ``app``: ``/`` → ``/ui/``, the static files, and the model routes."""
    configs = {r.id: r for r in cell.cell.robots}
    cache: dict[str, RobotModelFiles] = {}

    def files_of(robot_id: str) -> RobotModelFiles:
        cell.robot(robot_id)  # unknown_robot (404) for ids the cell has not
        if robot_id not in cache:
            cache[robot_id] = model_files(configs[robot_id])
        return cache[robot_id]

    router = APIRouter(include_in_schema=False)

    @router.get("/", name="ui-root")
    async def root() -> Response:
        return RedirectResponse("/ui/", status_code=307)

    @router.get("/v1/ui/scene", name="ui-scene")
    async def scene() -> Response:
        robots = [_scene_entry(configs[rid], files_of(rid)) for rid in cell.robots]
        return Response(orjson.dumps({"robots": robots}), media_type="application/json")

    @router.get("/v1/ui/robots/{robot_id}/urdf", name="ui-urdf")
    async def urdf(robot_id: str) -> Response:
        return Response(
            files_of(robot_id).urdf, media_type="application/xml", headers={"Cache-Control": _CACHE}
        )

    @router.get("/v1/ui/robots/{robot_id}/meshes/{index}/{name}", name="ui-mesh")
    async def mesh(robot_id: str, index: int, name: str) -> Response:
        meshes = files_of(robot_id).meshes
        if not 0 <= index < len(meshes) or meshes[index].name != name:
            raise HTTPException(404)
        path = meshes[index]
        return FileResponse(
            path, media_type=_MEDIA.get(path.suffix.lower(), "application/octet-stream"),
            headers={"Cache-Control": _CACHE},
        )

    app.include_router(router)
    app.mount("/ui", StaticFiles(directory=STATIC_DIR, html=True), name="ui")

