"""An FR3 MJCF for franka-sim that works offline, made from example-robot-data's Panda URDF.

franka-sim's default model is downloaded on first use; offline it needs a local MJCF through
``$FR3_MJCF``. This module makes one from files already installed (no mesh is committed):

1. :func:`arm_urdf`: example-robot-data's ``panda.urdf`` without visuals and without the hand
   (links and joints), ``panda_jointK``/``panda_linkK`` renamed ``fr3_jointK``/``fr3_linkK`` (the
   prefix franka-sim looks for), and a ``<mujoco><compiler meshdir=.../></mujoco>`` element pointing
   at the collision meshes;
2. :func:`compile_mjcf` (run by a Python that has ``mujoco``: franka-sim's own venv): load it with
   ``mujoco.MjModel.from_xml_path``, save it with ``mujoco.mj_saveLastXML``, give every joint
   ``damping="1"`` and an ``armature`` of :data:`JOINT_ARMATURE`, and exclude the contact of the
   base (fused into the world body) with link 1, as Menagerie's FR3 model does.

Why the joint terms: franka-sim servos each joint explicitly (``qfrc_applied`` from a PD law with
Menagerie's gains, up to 4500 N·m/rad and 450 N·m·s/rad) at a 1 ms step. The URDF's near-zero
damping let joints 1, 3 and 7 drift 0.2 rad from the command. With ``armature="0.1"`` a held
pose tracks within 0.005 rad except where joints 1 and 3 are coaxial (joint 2 at 0, franka-sim's
start pose): their anti-phase mode then moves only link 2 and the rotors, kd·dt/I exceeds 2 and
the explicit damping term goes unstable, a 500 Hz limit cycle of ±87 N·m that held joint 1
0.014 rad off its command. An armature of 0.3 keeps kd·dt/I below 2 there (measured: the
cycle is gone, the pose held to 1e-4 rad).

Panda and FR3 kinematics are identical (configs/FACTS.md A1), so this model's joints move the arm
wosplan plans for with the same Panda URDF.

    python -m wosplan.drivers.libfranka.mjcf OUT.xml --python ~/.cache/.../bin/python
"""

from __future__ import annotations

import argparse
import hashlib
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

__all__ = [
    "JOINT_ARMATURE",
    "JOINT_DAMPING",
    "arm_urdf",
    "compile_mjcf",
    "mjcf_key",
    "panda_urdf_path",
    "write_mjcf",
]

JOINT_DAMPING = 1.0
"""[N·m·s/rad] every joint's damping in the MJCF (see the module docstring)."""
JOINT_ARMATURE = 0.3
"""[kg·m²] every joint's armature (rotor inertia) in the MJCF (see the module docstring)."""

_HAND = ("panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger")
_RENAME = re.compile(r"\bpanda_(joint|link)(\d)\b")


def panda_urdf_path() -> Path:
    """example-robot-data's ``panda_description/urdf/panda.urdf`` (the kinematics wosplan uses)."""
    from wosplan.kinematics.urdf import package_share_dir

    return package_share_dir() / "panda_description" / "urdf" / "panda.urdf"


def arm_urdf(urdf: Path) -> str:
    """The arm-only URDF text for MuJoCo (see step 1 of the module docstring)."""
    tree = ET.parse(urdf)
    root = tree.getroot()
    for link in list(root.findall("link")):
        if link.get("name") in _HAND:
            root.remove(link)
            continue
        for vis in link.findall("visual"):
            link.remove(vis)
    for joint in list(root.findall("joint")):
        if joint.find("child").get("link") in _HAND:
            root.remove(joint)
    meshdir = urdf.resolve().parent.parent / "meshes" / "collision"
    mj = ET.Element("mujoco")
    ET.SubElement(mj, "compiler", meshdir=str(meshdir), balanceinertia="true", discardvisual="true")
    root.insert(0, mj)
    text = ET.tostring(root, encoding="unicode")
    return _RENAME.sub(lambda m: f"fr3_{m.group(1)}{m.group(2)}", text)


_COMPILE = r"""
import sys, xml.etree.ElementTree as ET
import mujoco
src, out, damping, armature = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
mujoco.mj_saveLastXML(out, mujoco.MjModel.from_xml_path(src))
tree = ET.parse(out)
root = tree.getroot()
n = 0
for j in root.iter("joint"):
    j.set("damping", damping)
    j.set("armature", armature)
    n += 1
# link0 is fused into the world body: exclude its contact with link1, as Menagerie's FR3 does
contact = root.find("contact")
if contact is None:
    contact = ET.SubElement(root, "contact")
ET.SubElement(contact, "exclude", body1="world", body2="fr3_link1")
tree.write(out)
model = mujoco.MjModel.from_xml_path(out)
print(n, model.njnt, model.nv)
"""


def compile_mjcf(urdf_text: str, out: Path, python: str | Path = sys.executable) -> Path:
    """Compile ``urdf_text`` to the MJCF ``out`` with ``python`` (which must import ``mujoco``).

    Raises:
        RuntimeError: ``mujoco`` failed (its message included), or the model has no 7 arm joints.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    src = out.with_suffix(".urdf")
    src.write_text(urdf_text)
    proc = subprocess.run(
        [str(python), "-c", _COMPILE, str(src), str(out), f"{JOINT_DAMPING:g}", f"{JOINT_ARMATURE:g}"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"compiling the FR3 MJCF with {python} failed: {proc.stderr.strip()[-2000:]}")
    counts = proc.stdout.split()
    if len(counts) != 3 or int(counts[2]) != 7:
        raise RuntimeError(
            f"the compiled FR3 MJCF has {counts[-1] if counts else '?'} degrees of freedom, not 7"
        )
    return out


def mjcf_key(urdf: Path | None = None) -> str:
    """A short hash of everything the MJCF is made from (URDF text, compile step, joint terms): a
    cached MJCF under this key is current."""
    h = hashlib.sha256(arm_urdf(urdf or panda_urdf_path()).encode())
    h.update(f"{_COMPILE}{JOINT_DAMPING!r}{JOINT_ARMATURE!r}".encode())
    return h.hexdigest()[:12]


def write_mjcf(out: Path, python: str | Path = sys.executable, urdf: Path | None = None) -> Path:
    """Make the FR3 MJCF at ``out`` from the installed Panda URDF (steps 1 and 2); returns ``out``."""
    return compile_mjcf(arm_urdf(urdf or panda_urdf_path()), out, python)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("out", type=Path, help="the MJCF file to write")
    ap.add_argument("--python", default=sys.executable, help="a Python that imports mujoco (franka-sim's)")
    args = ap.parse_args(argv)
    print(write_mjcf(args.out, args.python))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
