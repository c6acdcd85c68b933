"""How the replay draws a robot other than the Panda: the meshes its own URDF names.

A robot file's URDF (sim/robots/*.toml) names its visual meshes, e.g. the UR5's
`package://example-robot-data/robots/ur_description/meshes/ur5/visual/base.dae`. The kinematic URDF the
`Robot` carries (sim/robot/files.py composes it) has no <visual> elements; the display URDF made here is
that kinematic URDF with each link's <visual> elements taken back from the robot's own URDF, every mesh
path made absolute (Rerun's URDF loader is given files, not package:// URIs), so the replay poses the
same joints the sim ran and draws the robot's own meshes.

Where the mesh files are: `make meshes` (`python -m services.display_robot`, build.py) takes the visual
meshes of every shipped robot whose URDF comes from a wheel out of that wheel (a cmeel wheel keeps
`package://<pkg>/<rest>` at `cmeel.prefix/share/<pkg>/<rest>`) into `<display dir>/<robot name>/<pkg>/<rest>`,
converting COLLADA (.dae, which Rerun's Asset3D does not read) to .glb and copying .stl, .obj and .glb as
they are. A robot file with `urdf.file` whose meshes lie beside its URDF (a relative or absolute path in a
format Rerun reads) needs no build.

When a mesh is missing the robot is drawn with shapes instead (`shapes_urdf_text`): the URDF's own boxes,
cylinders and spheres, a rod along each joint's offset from its parent link, and the base's box.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PACKAGE = "package://"
FILE = "file://"
CMEEL_SHARE = "cmeel.prefix/share"  # where a cmeel wheel (example-robot-data's) keeps package://<pkg>/...
RERUN_FORMATS = (".glb", ".gltf", ".obj", ".stl")  # what Rerun's Asset3D reads (not .dae)
CONVERTED = {".dae": ".glb"}  # what the build converts, to what
ROD_RADIUS_M = 0.03  # the shapes' rods, from a link's origin to each child joint's
PRIMITIVES = ("box", "cylinder", "sphere")


def visual_meshes(urdf_text: str) -> list[str]:
    """The mesh file names of every <visual> of a URDF, each once, in the order they appear."""
    out: list[str] = []
    for mesh in ET.fromstring(urdf_text).iterfind("link/visual/geometry/mesh"):
        name = mesh.get("filename", "")
        if name and name not in out:
            out.append(name)
    return out


def package_member(uri: str) -> str:
    """`package://<pkg>/<rest>` -> the member of a cmeel wheel that holds it (`cmeel.prefix/share/<pkg>/<rest>`)."""
    if not uri.startswith(PACKAGE):
        raise ValueError(f"not a package:// URI: {uri!r}")
    return f"{CMEEL_SHARE}/{uri[len(PACKAGE) :]}"


def built_name(uri: str) -> str:
    """Where the build puts the mesh `uri` (a package:// URI) in a robot's mesh directory: `<pkg>/<rest>`,
    its suffix the converted one (.dae -> .glb)."""
    rel = Path(uri[len(PACKAGE) :] if uri.startswith(PACKAGE) else uri.lstrip("/"))
    return str(rel.with_suffix(CONVERTED.get(rel.suffix.lower(), rel.suffix)))


def resolve_mesh(uri: str, urdf_dir: Path | None, mesh_dir: Path | None) -> Path | None:
    """The file Rerun can read for the URDF's mesh `uri`: the built one in `mesh_dir`, else (for a path or
    file:// URI, relative to `urdf_dir`) the file itself when Rerun reads its format; None when neither."""
    if mesh_dir is not None:
        built = mesh_dir / built_name(uri)
        if built.is_file():
            return built.resolve()
    if uri.startswith(PACKAGE):
        return None
    path = Path(uri[len(FILE) :] if uri.startswith(FILE) else uri)
    if not path.is_absolute() and urdf_dir is not None:
        path = urdf_dir / path
    return path.resolve() if path.is_file() and path.suffix.lower() in RERUN_FORMATS else None


def missing_robot_meshes(source_text: str, urdf_dir: Path | None, mesh_dir: Path | None) -> list[str]:
    """The visual meshes of the robot's own URDF that `resolve_mesh` finds no readable file for."""
    return [u for u in visual_meshes(source_text) if resolve_mesh(u, urdf_dir, mesh_dir) is None]


@dataclass(frozen=True)
class DisplayUrdf:
    """A display URDF: its text and how it draws the robot (`meshes` or `shapes`)."""

    text: str
    geometry: str


def _links(root: ET.Element) -> dict[str, ET.Element]:
    return {link.get("name", ""): link for link in root.iter("link")}


def _visuals_first(link: ET.Element, visuals: list[ET.Element]) -> None:
    for old in link.findall("visual"):
        link.remove(old)
    for i, v in enumerate(visuals):
        link.insert(i, v)


def _box_visual(collision: ET.Element) -> ET.Element:
    visual = ET.Element("visual")
    for child in collision:
        visual.append(child)
    return visual


def mesh_urdf_text(
    kinematic_text: str, source_text: str, urdf_dir: Path | None, mesh_dir: Path | None
) -> str:
    """The kinematic URDF with each link's <visual> elements from the robot's own URDF (`source_text`), every
    mesh path absolute (`resolve_mesh`; raises ValueError for one it cannot resolve), and the base box a
    [mount] added drawn from its collision box."""
    root = ET.fromstring(kinematic_text)
    source = _links(ET.fromstring(source_text))
    for name, link in _links(root).items():
        if name in source:
            visuals = [ET.fromstring(ET.tostring(v)) for v in source[name].findall("visual")]
            for mesh in (m for v in visuals for m in v.iterfind("geometry/mesh")):
                path = resolve_mesh(mesh.get("filename", ""), urdf_dir, mesh_dir)
                if path is None:
                    raise ValueError(f"no readable file for the mesh {mesh.get('filename')!r} of link {name}")
                mesh.set("filename", str(path))
            _visuals_first(link, visuals)
        elif not link.findall("visual"):  # a base the robot file added ([mount]): its box
            _visuals_first(
                link,
                [_box_visual(c) for c in link.findall("collision") if c.find("geometry/box") is not None],
            )
    return ET.tostring(root, encoding="unicode")


def _z_to(d: np.ndarray) -> tuple[float, float, float]:
    """rpy of a rotation that turns +z onto the unit vector d (URDF: R = Rz(y) Ry(p) Rx(r))."""
    pitch = float(np.arctan2(np.hypot(d[0], d[1]), d[2]))
    yaw = float(np.arctan2(d[1], d[0])) if np.hypot(d[0], d[1]) > 1e-12 else 0.0
    return 0.0, pitch, yaw


def _rod(xyz: np.ndarray) -> ET.Element:
    """A cylinder visual from a link's origin to `xyz` (its child joint's origin, in the link's frame)."""
    length = float(np.linalg.norm(xyz))
    visual = ET.Element("visual")
    ET.SubElement(
        visual,
        "origin",
        xyz=" ".join(repr(float(v) / 2 + 0.0) for v in xyz),
        rpy=" ".join(repr(v + 0.0) for v in _z_to(xyz / length)),
    )
    ET.SubElement(
        ET.SubElement(visual, "geometry"), "cylinder", radius=repr(ROD_RADIUS_M), length=repr(length)
    )
    return visual


def shapes_urdf_text(
    kinematic_text: str, source_text: str, base_link: str, base_lwh: tuple[float, float, float]
) -> str:
    """The kinematic URDF drawn with shapes: each link's boxes, cylinders and spheres from the robot's own
    URDF, a rod along every joint offset of 1 cm or more, and on the base link the base's box (length,
    width, height [m] `base_lwh`, on the ground) when the URDF gives it no shape."""
    root = ET.fromstring(kinematic_text)
    source = _links(ET.fromstring(source_text))
    links = _links(root)
    drawn: dict[str, list[ET.Element]] = {}
    for name in links:
        own = source[name].findall("visual") if name in source else []
        drawn[name] = [
            ET.fromstring(ET.tostring(v))
            for v in own
            if v.find("geometry") is not None and any(v.find(f"geometry/{p}") is not None for p in PRIMITIVES)
        ]
    if base_link in links and not drawn[base_link]:
        l, w, h = base_lwh
        visual = ET.Element("visual")
        ET.SubElement(visual, "origin", xyz=f"0 0 {h / 2!r}", rpy="0 0 0")
        ET.SubElement(ET.SubElement(visual, "geometry"), "box", size=f"{l!r} {w!r} {h!r}")
        drawn[base_link].insert(0, visual)
    for joint in root.iter("joint"):
        parent = joint.find("parent")
        origin = joint.find("origin")
        if parent is None or origin is None:
            continue
        xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
        if parent.get("link") in drawn and np.linalg.norm(xyz) >= 0.01:
            drawn[parent.get("link", "")].append(_rod(xyz))
    for name, link in links.items():
        _visuals_first(link, drawn[name])
    return ET.tostring(root, encoding="unicode")


def robot_display_urdf(
    kinematic_text: str,
    source_text: str,
    *,
    urdf_dir: Path | None,
    mesh_dir: Path | None,
    base_link: str,
    base_lwh: tuple[float, float, float],
) -> DisplayUrdf:
    """The robot's display URDF: with its meshes when its URDF names some and every one resolves, else
    with shapes."""
    named = visual_meshes(source_text)
    if mesh_dir is not None and named and not missing_robot_meshes(source_text, urdf_dir, mesh_dir):
        return DisplayUrdf(mesh_urdf_text(kinematic_text, source_text, urdf_dir, mesh_dir), "meshes")
    return DisplayUrdf(shapes_urdf_text(kinematic_text, source_text, base_link, base_lwh), "shapes")
