"""The replay of a robot other than the Panda (#18): a UR5 run (`irmpc run --robot ur5_omni`, lockstep, 1 s)
and its run.rrd, read back: the UR5's six joints posed where the sim's FK puts its flange, its own meshes
(or its shapes), none of the Panda's names; the robot taken from the recorder's metadata, and a robot that
does not fit the recording refused."""

from __future__ import annotations

import contextlib
import io
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from services.cli import main
from services.display_robot import default_dir
from services.display_robot.robot_meshes import (
    built_name,
    missing_robot_meshes,
    package_member,
    visual_meshes,
)
from services.errors import ServicesError
from services.replay import read_recording, replay
from sim.errors import SimError
from sim.kinematics import ArmKinematics, T_world_base
from sim.robot import load_robot
from tests.services.test_display_robot import _tf_rows, drawn_link_poses
from tests.services.test_replay import _record

UR5 = "ur5_omni"
UR5_LINKS = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
GEOMETRY = "/world/robot/ur5/visual_geometries"  # the UR5's URDF is named "ur5"
FLANGE_TOL_M = 1e-6


def _ur5_meshes_missing() -> list[str]:
    try:
        robot = load_robot(UR5)
    except SimError as exc:  # its URDF not extracted (make robots): the tests that load it say so
        return [str(exc)]
    own = open(robot.urdf_file).read()
    return missing_robot_meshes(own, None, default_dir() / UR5)


needs_ur5_meshes = pytest.mark.skipif(
    bool(_ur5_meshes_missing()), reason=f"no built UR5 meshes in {default_dir() / UR5} (make meshes)"
)


@pytest.fixture(scope="module")
def ur5_run(tmp_path_factory) -> dict:
    """`irmpc run --robot ur5_omni --planner fixed`, 1 s lockstep, with its run.rrd (the replay)."""
    out = tmp_path_factory.mktemp("ur5-replay")
    argv = ["run", "--robot", UR5, "--scenario", "linear", "--planner", "fixed", "--duration-s", "1"]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main([*argv, "--json", "--out", str(out)]) == 0
    folder = out / "linear" / "fixed"
    return {"figures": json.loads(stdout.getvalue()), "mcap": folder / "run.mcap", "rrd": folder / "run.rrd"}


def _entities(rrd) -> set[str]:
    return {chunk.entity_path for chunk in RrdReader(rrd).stream().to_chunks()}


def _flange_error_m(rrd, mcap, robot) -> tuple[int, float]:
    """(poses, worst |drawn tool0 - FK flange| [m]): the .rrd's transforms composed from the world to
    the flange link, against the sim's FK of the recorded joints on the recorded base."""
    static, timed, _ = _tf_rows(rrd)
    kin = ArmKinematics(robot)
    states = {s.header.sim_time_ns: s for s in read_recording(mcap).get("sim/state")}
    poses = list(drawn_link_poses(static, timed, robot.arm_joint_names, robot.flange_link))
    assert poses
    worst = 0.0
    for t_ns, T in poses:
        s = states[t_ns]
        T_fk = T_world_base(s.base_x, s.base_y, s.base_yaw) @ robot.T_base_armbase @ kin.fk(np.array(s.q))
        worst = max(worst, float(np.linalg.norm(T[:3, 3] - T_fk[:3, 3])))
    return len(poses), worst


def test_the_ur5_s_recording_names_its_robot(ur5_run):
    assert ur5_run["figures"]["success"] is True
    meta = read_recording(ur5_run["mcap"]).meta
    assert meta["robot_model"] == UR5 and meta["robot_hash"] == load_robot(UR5).model_hash


def test_a_robot_file_changed_since_the_recording_is_refused(ur5_run, tmp_path):
    """Same name, another model (the arm mounted 5 cm further forward): the recorder's model hash says
    the recording is not of it."""
    own = Path(load_robot(UR5).robot_file).read_text()
    assert "xyz = [0.25, 0.0, 0.296]" in own
    moved = tmp_path / "ur5_moved.toml"
    moved.write_text(own.replace("xyz = [0.25, 0.0, 0.296]", "xyz = [0.30, 0.0, 0.296]"))
    recorded, changed = load_robot(UR5).model_hash, load_robot(moved).model_hash
    assert recorded != changed
    with pytest.raises(ServicesError, match=rf"model {recorded} .* is model {changed}, a robot file changed"):
        replay(ur5_run["mcap"], rrd=tmp_path / "s.rrd", robot=moved)


def test_the_ur5_s_run_rrd_poses_its_six_joints_where_fk_puts_its_flange(ur5_run):
    robot = load_robot(UR5)
    paths = _entities(ur5_run["rrd"])
    joints = {p.rsplit("/", 1)[1] for p in paths if p.startswith("/world/robot/joints/")}
    assert joints == set(robot.arm_joint_names) and len(joints) == 6
    assert not [p for p in paths if "panda" in p.lower()]  # none of the Panda's links, joints or meshes
    n, worst = _flange_error_m(ur5_run["rrd"], ur5_run["mcap"], robot)
    assert n == 101 and worst < FLANGE_TOL_M, worst  # 1 s at the replay's 100 poses per second


def _view_queries(rrd) -> list[str]:
    """The entity filters of the .rrd's blueprint views (ViewContents:query)."""
    reader = RrdReader(rrd)
    out: list[str] = []
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        batch = chunk.to_record_batch()
        if "ViewContents:query" in batch.schema.names:
            for row in batch.column("ViewContents:query").to_pylist():
                out.extend(row or [])
    return out


def test_the_ur5_s_collision_geometry_is_hidden_as_the_panda_s(ur5_run):
    assert "- /world/robot/ur5/collision_geometries/**" in _view_queries(ur5_run["rrd"])


@needs_ur5_meshes
def test_the_ur5_s_run_rrd_draws_the_meshes_its_urdf_names(ur5_run):
    _, _, meshes = _tf_rows(ur5_run["rrd"])
    for link in UR5_LINKS:
        m = meshes[f"{GEOMETRY}/{link}/visual_0"]
        assert m.get("Asset3D:media_type") == ["model/gltf-binary"], (link, sorted(m))  # its .dae, as .glb
        assert m.get("CoordinateFrame:frame") == [link]
    base = meshes[f"{GEOMETRY}/mobile_base/visual_0"]  # the robot file's base box, from its [base]
    assert np.allclose(np.array(base["Boxes3D:half_sizes"]) * 2, [0.960, 0.793, 0.296])


def test_without_meshes_the_ur5_is_drawn_with_shapes_said_once(ur5_run, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="irmpc.replay"):
        summary = replay(ur5_run["mcap"], rrd=tmp_path / "s.rrd", display_dir=tmp_path / "none")
    assert summary.robot_model == UR5 and summary.robot_geometry == "shapes"
    said = [r.getMessage() for r in caplog.records if "meshes" in r.getMessage()]
    assert len(said) == 1 and "make meshes" in said[0] and UR5 in said[0], said
    _, _, meshes = _tf_rows(tmp_path / "s.rrd")
    assert not any("Asset3D:blob" in m for m in meshes.values())
    rods = {e.split("/")[-2] for e, m in meshes.items() if "Cylinders3D:lengths" in m}
    assert set(UR5_LINKS[:-1]) <= rods  # a rod from each link to its child joint
    assert not [p for p in _entities(tmp_path / "s.rrd") if "panda" in p.lower()]
    n, worst = _flange_error_m(tmp_path / "s.rrd", ur5_run["mcap"], load_robot(UR5))
    assert worst < FLANGE_TOL_M, worst


def test_a_robot_that_does_not_fit_the_recording_is_refused(ur5_run, tmp_path, capsys):
    rrd = tmp_path / "s.rrd"
    assert main(["replay", str(ur5_run["mcap"]), "--rrd", str(rrd), "--robot", "tiago"]) == 2
    said = capsys.readouterr().err
    assert "a recording of robot 'ur5_omni'" in said and "not of 'tiago'" in said, said
    assert main(["replay", str(ur5_run["mcap"]), "--rrd", str(rrd), "--robot", UR5, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["robot_model"] == UR5
    # a recording without the recorder's metadata (a Panda's, scripted): its states' 7 joints
    panda = tmp_path / "panda.mcap"
    _record(panda, ticks=20)
    with pytest.raises(ServicesError, match=r"states carry 7 joint angles; robot 'ur5_omni' .* has 6"):
        replay(panda, rrd=rrd, robot=UR5)
    assert replay(panda, rrd=rrd).robot_model == "panda_scout"  # the default, as before


def test_a_urdf_s_package_uris_map_to_the_wheel_and_the_built_meshes():
    uri = "package://example-robot-data/robots/ur_description/meshes/ur5/visual/base.dae"
    assert (
        package_member(uri)
        == "cmeel.prefix/share/example-robot-data/robots/ur_description/meshes/ur5/visual/base.dae"
    )
    assert built_name(uri) == "example-robot-data/robots/ur_description/meshes/ur5/visual/base.glb"
    assert built_name(uri.replace(".dae", ".stl")).endswith("base.stl")  # Rerun reads .stl as it is
    own = open(load_robot(UR5).urdf_file).read()
    assert len(visual_meshes(own)) == 7  # one per UR5 link


@needs_ur5_meshes
def test_the_built_ur5_meshes_are_what_their_manifest_says():
    import hashlib

    mesh_dir = default_dir() / UR5
    manifest = json.loads((mesh_dir / "manifest.json").read_text())
    own = open(load_robot(UR5).urdf_file).read()
    assert sorted(manifest["meshes"]) == sorted(visual_meshes(own))
    for uri, entry in manifest["meshes"].items():
        data = (mesh_dir / entry["file"]).read_bytes()
        assert entry["file"] == built_name(uri) and data[:4] == b"glTF", uri  # .dae -> binary glTF
        assert hashlib.sha256(data).hexdigest() == entry["sha256"]


def test_the_shapes_rods_run_from_each_link_to_its_child_joint():
    """Each rod of the shapes URDF: a cylinder centred halfway to its child joint's origin, its axis on
    the offset, as long as it; the base's box on the ground."""
    import xml.etree.ElementTree as ET

    from services.display_robot.robot_meshes import shapes_urdf_text
    from sim.robot import rpy_to_matrix

    robot = load_robot(UR5)
    b = robot.base
    root = ET.fromstring(
        shapes_urdf_text(
            robot.urdf_text,
            open(robot.urdf_file).read(),
            robot.base_link,
            (b.length_m, b.width_m, b.height_m),
        )
    )
    offsets = {}
    for joint in root.iter("joint"):
        xyz = np.array([float(v) for v in joint.find("origin").get("xyz").split()])
        if np.linalg.norm(xyz) >= 0.01:
            offsets.setdefault(joint.find("parent").get("link"), []).append(xyz)
    rods = 0
    for link in root.iter("link"):
        for visual in link.findall("visual"):
            cyl = visual.find("geometry/cylinder")
            if cyl is None:
                continue
            origin = visual.find("origin")
            centre = np.array([float(v) for v in origin.get("xyz").split()])
            axis = rpy_to_matrix(np.array([float(v) for v in origin.get("rpy").split()]))[:, 2]
            d = 2 * centre
            assert any(np.allclose(d, o) for o in offsets[link.get("name")])
            assert np.allclose(axis, d / np.linalg.norm(d)) and float(cyl.get("length")) == pytest.approx(
                np.linalg.norm(d)
            )
            rods += 1
    assert rods == sum(len(v) for v in offsets.values()) >= 6
    box = root.find(f"link[@name='{robot.base_link}']/visual/geometry/box")
    assert box is not None and np.allclose([float(v) for v in box.get("size").split()], [0.960, 0.793, 0.296])
