"""How the replay draws the robot: real Panda meshes, apart from the kinematic URDF.

The kinematic URDF (sim/robot/panda_scout.urdf) stays as it is: the robot's hash is computed from its
text, and its shapes are the collision model. The display description (`panda_scout.json` beside this
file) names one visual mesh per Panda link and its visual origin in the link's frame, with the joint
frames the meshes were drawn for (franka_description's, which a test checks against the kinematic URDF).
The meshes themselves are built, not committed: `make meshes` runs `python -m services.display_robot`,
which takes franka_description's .dae files (Apache-2.0) from example-robot-data's wheel and writes
one .glb per link to `build/display_robot/` (trimesh; Rerun's Asset3D does not read .dae), and for
MuJoCo's renders (services/experiments/render.py) one .obj per colour of each link, which the manifest
lists with their colours (`obj_meshes` reads them).

The replay (services/replay.py) calls `display_urdf_text` to swap the Panda links' shapes for the meshes
in a copy of the kinematic URDF and logs that copy with Rerun's URDF loader: one static Asset3D per link
in the link's frame; the per-frame joint transforms come from the kinematic URDF, unchanged. When the
meshes are missing it draws today's shapes (`missing_meshes` says which).

Another robot (the UR5, the Tiago) is drawn with the meshes its own URDF names: robot_meshes.py makes its
display URDF, and `make meshes` builds those meshes from its wheel into `<display dir>/<robot name>/`.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.errors import ServicesError
from sim.robot import make_transform

ROOT = Path(__file__).resolve().parents[2]
DESCRIPTION = Path(__file__).with_name("panda_scout.json")
MANIFEST = "manifest.json"  # what the build wrote, beside the meshes
ENV_DIR = "IRMPC_DISPLAY_DIR"


def default_dir() -> Path:
    """Where the built meshes are: $IRMPC_DISPLAY_DIR, else build/display_robot in the checkout."""
    env = os.environ.get(ENV_DIR)
    return Path(env) if env else ROOT / "build" / "display_robot"


@dataclass(frozen=True)
class LinkVisual:
    """One link's mesh: `mesh` its path in the source package, `T_link_visual` (4x4) where it sits in the
    link's frame (the URDF visual origin)."""

    link: str
    mesh: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]

    @property
    def T_link_visual(self) -> np.ndarray:
        return make_transform(np.array(self.xyz), np.array(self.rpy))

    @property
    def glb(self) -> str:
        """The built mesh's file name in the display directory."""
        return f"{self.link}.glb"


@dataclass(frozen=True)
class JointFrame:
    """A joint frame the meshes were drawn for: `T_parent_child` at zero joint angle (4x4)."""

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]

    @property
    def T_parent_child(self) -> np.ndarray:
        return make_transform(np.array(self.xyz), np.array(self.rpy))


@dataclass(frozen=True)
class DisplayDescription:
    robot: str
    source: dict
    links: dict[str, LinkVisual]
    joints: dict[str, JointFrame]


def load_description(path: Path | str = DESCRIPTION) -> DisplayDescription:
    """The display description (panda_scout.json)."""
    raw = json.loads(Path(path).read_text())
    try:
        links = {
            name: LinkVisual(name, v["mesh"], tuple(v["xyz"]), tuple(v["rpy"]))
            for name, v in raw["links"].items()
        }
        joints = {
            name: JointFrame(name, j["parent"], j["child"], tuple(j["xyz"]), tuple(j["rpy"]))
            for name, j in raw["joints"].items()
        }
        return DisplayDescription(raw["robot"], dict(raw["source"]), links, joints)
    except (KeyError, TypeError) as exc:
        raise ServicesError(
            f"{path} is not a display description (needs robot, source, links{{mesh, xyz, rpy}}, "
            f"joints{{parent, child, xyz, rpy}}): {exc!r}"
        ) from None


def missing_meshes(desc: DisplayDescription, mesh_dir: Path) -> list[str]:
    """The links whose built mesh is not in `mesh_dir` (all of them when it does not exist)."""
    return [v.link for v in desc.links.values() if not (mesh_dir / v.glb).is_file()]


@dataclass(frozen=True)
class ObjPart:
    """One of a link's .obj meshes (for MuJoCo, which reads no colours from it): `path` the file,
    `rgba` its colour (0..1), its vertices in the link's mesh frame (the visual origin's)."""

    path: Path
    rgba: tuple[float, float, float, float]


def obj_meshes(desc: DisplayDescription, mesh_dir: Path) -> dict[str, tuple[ObjPart, ...]]:
    """Per described link, its .obj parts as the manifest in `mesh_dir` lists them; only the links whose
    parts are all there (none without a manifest, or one built before the .obj files were)."""
    try:
        links = json.loads((mesh_dir / MANIFEST).read_text())["links"]
    except (OSError, ValueError, KeyError):
        return {}
    out = {}
    for name in desc.links:
        entries = links.get(name, {}).get("obj") or []
        parts = tuple(ObjPart(mesh_dir / e["file"], tuple(e["rgba"])) for e in entries)
        if parts and all(p.path.is_file() for p in parts):
            out[name] = parts
    return out


def display_urdf_text(urdf_text: str, desc: DisplayDescription, mesh_dir: Path) -> str:
    """The kinematic URDF with each described link's <visual> shapes replaced by its mesh (an absolute
    path into `mesh_dir`, at the link's visual origin). Joints, collisions and the links not described
    (the base) are left as they are."""
    root = ET.fromstring(urdf_text)
    by_name = {link.get("name"): link for link in root.iter("link")}
    unknown = sorted(set(desc.links) - set(by_name))
    if unknown:
        raise ServicesError(
            f"display description names links the URDF lacks: {unknown}; it has {sorted(by_name)}"
        )
    for name, v in desc.links.items():
        link = by_name[name]
        for old in link.findall("visual"):
            link.remove(old)
        visual = ET.Element("visual")
        ET.SubElement(visual, "origin", xyz=" ".join(map(repr, v.xyz)), rpy=" ".join(map(repr, v.rpy)))
        geometry = ET.SubElement(visual, "geometry")
        ET.SubElement(geometry, "mesh", filename=str((mesh_dir / v.glb).resolve()))
        link.insert(0, visual)
    return ET.tostring(root, encoding="unicode")


__all__ = [
    "DESCRIPTION",
    "DisplayDescription",
    "JointFrame",
    "LinkVisual",
    "ObjPart",
    "default_dir",
    "display_urdf_text",
    "load_description",
    "missing_meshes",
    "obj_meshes",
]
