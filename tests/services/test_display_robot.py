"""The replay's Panda meshes (services/display_robot): the display description agrees with the kinematic
URDF, and a replay puts every link's mesh where the kinematics say, to within 1 mm at the EE.

The tests that read built meshes skip when `make meshes` has not run (`make test` runs it first)."""

import collections
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from services.display_robot import (
    default_dir,
    display_urdf_text,
    load_description,
    missing_meshes,
    obj_meshes,
)
from services.replay import ARM_JOINTS, DEFAULT_URDF, read_recording, replay
from sim.kinematics import ArmKinematics, T_world_base
from sim.robot import FLANGE_LINK, load_robot, make_transform

PANDA_LINKS = [f"panda_link{i}" for i in range(8)]
EE_TOL_M = 1e-3

needs_meshes = pytest.mark.skipif(
    bool(missing_meshes(load_description(), default_dir())),
    reason=f"no built Panda meshes in {default_dir()} (make meshes)",
)


def _urdf_joints() -> dict[str, tuple[str, str, np.ndarray]]:
    """name -> (parent, child, T_parent_child at zero angle) of the kinematic URDF."""
    root = ET.parse(DEFAULT_URDF).getroot()
    out = {}
    for j in root.iter("joint"):
        o = j.find("origin")
        xyz = np.array([float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()])
        rpy = np.array([float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()])
        out[j.get("name")] = (
            j.find("parent").get("link"),
            j.find("child").get("link"),
            make_transform(xyz, rpy),
        )
    return out


def _Rz(a: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def test_the_description_covers_the_panda_links_with_the_urdfs_joint_frames():
    desc = load_description()
    root = ET.parse(DEFAULT_URDF).getroot()
    urdf_links = {link.get("name") for link in root.iter("link")}
    assert set(desc.links) == set(PANDA_LINKS) and set(desc.links) <= urdf_links
    joints = _urdf_joints()
    assert set(ARM_JOINTS) | {"panda_joint8"} == set(desc.joints)
    for name, frame in desc.joints.items():
        parent, child, T = joints[name]
        assert (frame.parent, frame.child) == (parent, child), name
        assert np.allclose(frame.T_parent_child, T, atol=1e-9), name  # the frames the meshes were drawn in
    assert desc.joints["panda_joint8"].child == FLANGE_LINK
    assert desc.source["license"] == "Apache-2.0"


def test_the_mesh_drawn_links_and_ee_land_where_fk_says():
    """At seeded random joint angles: each link's mesh frame, chained through the description's joint
    frames and visual origins, against the kinematics the planner uses (sim.kinematics)."""
    desc = load_description()
    robot = load_robot()
    kin = ArmKinematics(robot)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        frames, T_ee = kin.joint_frames(q)  # (7, 4, 4) link1..7 in panda_link0, (4, 4)
        T = np.eye(4)  # panda_link0
        for i, name in enumerate(ARM_JOINTS):
            T = T @ desc.joints[name].T_parent_child @ _Rz(q[i])
            link = desc.joints[name].child
            T_mesh = T @ desc.links[link].T_link_visual
            T_mesh_want = frames[i] @ desc.links[link].T_link_visual
            assert np.linalg.norm(T_mesh[:3, 3] - T_mesh_want[:3, 3]) < EE_TOL_M, link
        T_drawn_ee = T @ desc.joints["panda_joint8"].T_parent_child
        assert np.linalg.norm(T_drawn_ee[:3, 3] - T_ee[:3, 3]) < EE_TOL_M
        assert np.allclose(T_drawn_ee[:3, :3], T_ee[:3, :3], atol=1e-6)


def test_the_display_urdf_keeps_the_kinematics_and_the_base_shapes(tmp_path):
    desc = load_description()
    text = display_urdf_text(DEFAULT_URDF.read_text(), desc, tmp_path)
    root = ET.fromstring(text)
    kin = ET.parse(DEFAULT_URDF).getroot()
    assert [ET.tostring(j) for j in root.iter("joint")] == [ET.tostring(j) for j in kin.iter("joint")]
    links = {link.get("name"): link for link in root.iter("link")}
    for name in PANDA_LINKS:
        (visual,) = links[name].findall("visual")
        assert visual.find("geometry/mesh").get("filename") == str((tmp_path / f"{name}.glb").resolve())
        assert links[name].find("collision/geometry/cylinder") is not None  # collisions untouched
    assert len(links["base_link"].findall("visual/geometry/box")) == 1  # the Scout keeps its shapes


def _record(path, ticks: int = 300):
    from tests.services.test_replay import _record as record

    record(path, ticks=ticks)


def _tf_rows(rrd) -> tuple[dict, dict, dict]:
    """(static child -> (parent, T), per-time {entity: [(t_ns, child, parent, T)]}, mesh entities)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    static: dict[str, tuple[str, np.ndarray]] = {}
    timed: dict[str, list] = collections.defaultdict(list)
    meshes: dict[str, dict] = collections.defaultdict(dict)

    def T_of(t, q):
        x, y, z, w = q
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        return T

    for chunk in RrdReader(rrd).stream().to_chunks():
        b = chunk.to_record_batch()
        cols = b.schema.names
        if "/visual_geometries/" in chunk.entity_path:
            m = meshes[chunk.entity_path]
            for name in cols:
                m[name] = b.column(name)[0].as_py()
        if "Transform3D:child_frame" not in cols:
            continue
        child = b.column("Transform3D:child_frame").to_pylist()
        parent = b.column("Transform3D:parent_frame").to_pylist()
        trans = b.column("Transform3D:translation").to_pylist()
        quat = b.column("Transform3D:quaternion").to_pylist()
        if chunk.is_static:
            for c, p, t, q in zip(child, parent, trans, quat, strict=True):
                static[c[0]] = (p[0], T_of(t[0], q[0]))
        else:
            times = b.column("sim_time").cast(pa.int64()).to_pylist()
            for k, c, p, t, q in zip(times, child, parent, trans, quat, strict=True):
                timed[chunk.entity_path].append((k, c[0], p[0], T_of(t[0], q[0])))
    return static, timed, meshes


def drawn_link_poses(static: dict, timed: dict, joint_names, link: str):
    """(t_ns, T_world_link) for each replayed pose: the .rrd's base and joint transforms at one time,
    composed with the static ones from `link` up to the world (tf#/world, the /world entity's frame)."""
    entities = ["/world/robot/base_tf"] + [f"/world/robot/joints/{j}" for j in joint_names]
    n = len(timed[entities[0]])
    assert all(len(timed[e]) == n for e in entities)
    for i in range(n):
        frames = dict(static)
        t_ns = timed[entities[0]][i][0]
        for e in entities:
            k, child, parent, T = timed[e][i]
            assert k == t_ns
            frames[child] = (parent, T)
        T, frame = np.eye(4), link
        while frame in frames:
            parent, T_pc = frames[frame]
            T, frame = T_pc @ T, parent
        assert frame == "tf#/world"
        yield t_ns, T


@needs_meshes
def test_a_replay_logs_every_links_mesh_where_fk_puts_it(tmp_path):
    """A scripted recording replayed with the built meshes: one static Asset3D per Panda link in its
    link's frame; the transforms the .rrd holds, composed from the world to panda_link7 and on through
    the mesh's pose and the description's flange, land on FK of the recorded joints within 1 mm."""
    desc = load_description()
    mcap_path, rrd = tmp_path / "s.mcap", tmp_path / "s.rrd"
    _record(mcap_path)
    summary = replay(mcap_path, rrd=rrd)
    assert summary.robot_geometry == "meshes"
    static, timed, meshes = _tf_rows(rrd)
    prefix = "/world/robot/panda_scout/visual_geometries"
    for link in PANDA_LINKS:
        m = meshes[f"{prefix}/{link}/visual_0"]
        assert m.get("Asset3D:media_type") == ["model/gltf-binary"], (link, sorted(m))
        assert m.get("CoordinateFrame:frame") == [link]
    assert any(
        "Boxes3D:half_sizes" in m for e, m in meshes.items() if "/base_link/" in e
    )  # the base's shapes
    assert not any("Asset3D:blob" in m for e, m in meshes.items() if "/base_link/" in e)
    mesh7 = meshes[f"{prefix}/panda_link7/visual_0"]
    T_link7_mesh = np.eye(4)
    if "InstancePoses3D:translations" in mesh7:
        from scipy.spatial.transform import Rotation

        T_link7_mesh[:3, 3] = mesh7["InstancePoses3D:translations"][0]
        T_link7_mesh[:3, :3] = Rotation.from_quat(mesh7["InstancePoses3D:quaternions"][0]).as_matrix()
    assert np.allclose(T_link7_mesh, desc.links["panda_link7"].T_link_visual, atol=1e-6)
    T_mesh_flange = (
        np.linalg.inv(desc.links["panda_link7"].T_link_visual) @ desc.joints["panda_joint8"].T_parent_child
    )

    robot = load_robot()
    kin = ArmKinematics(robot)
    states = {s.header.sim_time_ns: s for s in read_recording(mcap_path).get("sim/state")}
    poses = list(drawn_link_poses(static, timed, ARM_JOINTS, "panda_link7"))
    assert len(poses) == 30
    worst = 0.0
    for t_ns, T in poses:
        T_drawn_ee = T @ T_link7_mesh @ T_mesh_flange
        s = states[t_ns]
        T_fk = T_world_base(s.base_x, s.base_y, s.base_yaw) @ robot.T_base_armbase @ kin.fk(np.array(s.q))
        worst = max(worst, float(np.linalg.norm(T_drawn_ee[:3, 3] - T_fk[:3, 3])))
    assert worst < EE_TOL_M, worst


def test_missing_meshes_fall_back_to_the_urdfs_shapes_and_say_so_once(tmp_path, caplog):
    mcap_path = tmp_path / "s.mcap"
    _record(mcap_path, ticks=100)
    with caplog.at_level("WARNING", logger="irmpc.replay"):
        summary = replay(mcap_path, rrd=tmp_path / "s.rrd", display_dir=tmp_path / "none")
    assert summary.robot_geometry == "shapes"
    said = [r.getMessage() for r in caplog.records if "Panda meshes" in r.getMessage()]
    assert len(said) == 1 and "make meshes" in said[0], said
    assert summary.rows["world/robot/geometry"] == 1 and summary.rows["world/robot/joints/panda_joint1"] == 10


@needs_meshes
def test_the_built_meshes_are_what_the_manifest_says():
    import hashlib
    import json

    mesh_dir = default_dir()
    manifest = json.loads((mesh_dir / "manifest.json").read_text())
    desc = load_description()
    assert manifest["source"] == desc.source and set(manifest["links"]) == set(desc.links)
    for link, entry in manifest["links"].items():
        data = (mesh_dir / f"{link}.glb").read_bytes()
        assert data[:4] == b"glTF" and hashlib.sha256(data).hexdigest() == entry["sha256"], link
        assert entry["faces"] > 1000, link  # a real mesh, not a placeholder
    assert "Apache License" in (mesh_dir / "LICENSE").read_text()


needs_obj_meshes = pytest.mark.skipif(
    set(obj_meshes(load_description(), default_dir())) != set(PANDA_LINKS),
    reason=f"no built Panda .obj meshes in {default_dir()} (make meshes)",
)


@needs_obj_meshes
def test_the_obj_meshes_are_the_glbs_geometry_split_by_colour():
    """Per link, the .obj parts (MuJoCo's) are what the manifest says, and together hold the .glb's
    triangles where the .glb puts them (bounds to 1e-6 m), one part per colour."""
    import hashlib
    import json

    import trimesh

    mesh_dir = default_dir()
    manifest = json.loads((mesh_dir / "manifest.json").read_text())
    parts = obj_meshes(load_description(), mesh_dir)
    for link, entry in manifest["links"].items():
        objs = entry["obj"]
        assert [p.path.name for p in parts[link]] == [o["file"] for o in objs] != []
        assert [o["file"] for o in objs] == [f"{link}.{k}.obj" for k in range(len(objs))]
        meshes = []
        for o in objs:
            data = (mesh_dir / o["file"]).read_bytes()
            assert hashlib.sha256(data).hexdigest() == o["sha256"] and len(data) == o["bytes"], o["file"]
            mesh = trimesh.load(mesh_dir / o["file"], force="mesh", process=False)
            assert len(mesh.faces) == o["faces"] > 0, o["file"]
            assert len(o["rgba"]) == 4 and all(0.0 <= c <= 1.0 for c in o["rgba"]), o
            meshes.append(mesh)
        assert len({tuple(o["rgba"]) for o in objs}) == len(objs), link  # one part per colour
        assert [o["faces"] for o in objs] == sorted((o["faces"] for o in objs), reverse=True)
        glb = trimesh.load(mesh_dir / f"{link}.glb", force="scene")
        assert sum(o["faces"] for o in objs) == entry["faces"], link
        lo = np.min([m.bounds[0] for m in meshes], axis=0)
        hi = np.max([m.bounds[1] for m in meshes], axis=0)
        assert np.allclose([lo, hi], glb.bounds, atol=1e-6), (link, lo, hi, glb.bounds)


@needs_obj_meshes
def test_mujoco_compiles_every_obj_mesh():
    import mujoco

    spec = mujoco.MjSpec()
    for link, parts in obj_meshes(load_description(), default_dir()).items():
        for k, part in enumerate(parts):
            spec.add_mesh(name=f"{link}_{k}", file=str(part.path.resolve()))
            spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{link}_{k}")
    model = spec.compile()
    assert model.nmesh == sum(len(p) for p in obj_meshes(load_description(), default_dir()).values())
    assert (model.mesh_facenum > 0).all()


def test_obj_meshes_are_none_without_a_manifest_or_with_one_from_before_the_obj_files(tmp_path):
    import json

    desc = load_description()
    assert obj_meshes(desc, tmp_path / "none") == {}
    links = {name: {"from": v.mesh, "faces": 1} for name, v in desc.links.items()}  # a .glb-only build
    (tmp_path / "manifest.json").write_text(json.dumps({"source": desc.source, "links": links}))
    assert obj_meshes(desc, tmp_path) == {}
    links["panda_link3"]["obj"] = [{"file": "panda_link3.0.obj", "rgba": [1, 1, 1, 1]}]
    (tmp_path / "manifest.json").write_text(json.dumps({"source": desc.source, "links": links}))
    assert obj_meshes(desc, tmp_path) == {}  # listed but not there
    (tmp_path / "panda_link3.0.obj").write_text("v 0 0 0\n")
    (part,) = obj_meshes(desc, tmp_path)["panda_link3"]
    assert part.path == tmp_path / "panda_link3.0.obj" and part.rgba == (1, 1, 1, 1)


def test_the_build_says_how_to_fetch_the_wheel_when_it_is_missing(tmp_path, capsys, monkeypatch):
    from services.display_robot import build

    monkeypatch.setattr(build, "installed_source", lambda desc: None)
    assert build.main(["--wheels", str(tmp_path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "pip download example-robot-data==6.0.0 --no-deps" in err, err
    assert not (tmp_path / "out").exists()


def test_the_command_line_draws_shapes_on_request(tmp_path):
    import json
    import subprocess
    import sys

    from tests.procs import ROOT

    mcap_path = tmp_path / "s.mcap"
    _record(mcap_path, ticks=100)
    argv = [sys.executable, "-m", "services.cli", "replay", str(mcap_path), "--rrd", str(tmp_path / "s.rrd")]
    res = subprocess.run(
        argv + ["--no-meshes", "--json"], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["robot_geometry"] == "shapes"
    assert "Panda meshes" not in res.stderr  # asked for: nothing to warn about
