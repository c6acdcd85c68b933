"""Robot files (sim/robots/*.toml): the shipped robots load, the Panda-Scout is today's robot bit for bit, bad
files are refused naming the field, and each robot's kinematics match MuJoCo and finite differences.

The UR5's and the Tiago's URDFs come out of example-robot-data's wheel (`make robots`, which `make test`
runs first); their tests skip when it has not run."""

import json
import tomllib
import xml.etree.ElementTree as ET
import zipfile

import mujoco
import numpy as np
import pytest

from services.cli import main
from sim.errors import SimError
from sim.kinematics import ArmKinematics, T_world_base
from sim.model import EE_SITE, build_model, dof_index, qpos_index
from sim.robot import ARM_JOINTS, load_robot, make_transform, parse_urdf, shipped_robots, urdf_path
from sim.robot.files import wheel_urdf_path
from sim.robots import extract

PANDA_SCOUT_HASH = "09833d73f089fa61"  # what the cached IRM maps and networks in artifacts/irm carry
ROBOTS = ("panda_scout", "ur5_omni", "tiago", "fr3_scout")
N_JOINTS = {"panda_scout": 7, "ur5_omni": 6, "tiago": 7, "fr3_scout": 7}
BASE_KIND = {
    "panda_scout": "skid_steer",
    "ur5_omni": "omni",
    "tiago": "diff_drive",
    "fr3_scout": "skid_steer",
}


def _extracted(name: str) -> bool:
    urdf = tomllib.loads(shipped_robots()[name].read_text())["urdf"]
    return "wheel" not in urdf or wheel_urdf_path(urdf["wheel"], urdf["member"]).is_file()


def robot_param(name: str):
    return pytest.param(
        name, marks=pytest.mark.skipif(not _extracted(name), reason="`make robots` has not run"), id=name
    )


ALL = [robot_param(n) for n in ROBOTS]


@pytest.fixture(scope="module")
def robots():
    return {n: load_robot(n) for n in ROBOTS if _extracted(n)}


@pytest.mark.parametrize("name", ALL)
def test_shipped_robots_load(robots, name):
    robot = robots[name]
    assert robot.name == name and robot.n_joints == N_JOINTS[name] and robot.base.kind == BASE_KIND[name]
    assert np.all(robot.q_lower < robot.q_upper)
    assert np.all((robot.q_lower <= robot.q_home) & (robot.q_home <= robot.q_upper))
    assert load_robot(name).model_hash == robot.model_hash  # the composed URDF is deterministic


@pytest.mark.skipif(not _extracted("fr3_scout"), reason="`make robots` has not run")
def test_the_fr3s_kinematics_are_the_pandas_and_its_limits_its_own(robots):
    """fr3_scout (franky-sim's FR3 URDF, the franka service's model of an FR3): the same FK as the Panda-Scout
    at seeded configurations inside both ranges; the FR3's joint ranges (joint 4 up to -0.1169 rad)."""
    from sim.kinematics import ArmKinematics

    panda, fr3 = robots["panda_scout"], robots["fr3_scout"]
    lo, hi = np.maximum(panda.q_lower, fr3.q_lower), np.minimum(panda.q_upper, fr3.q_upper)
    kp, kf = ArmKinematics(panda), ArmKinematics(fr3)
    for q in np.random.default_rng(0).uniform(lo, hi, (10, 7)):
        np.testing.assert_allclose(
            kf.T_world_ee(q, (0.3, -0.2, 0.5)), kp.T_world_ee(q, (0.3, -0.2, 0.5)), atol=1e-12
        )
    assert fr3.q_upper[3] == pytest.approx(-0.1169) and fr3.tau_max.tolist() == [87.0] * 4 + [12.0] * 3


def test_the_shipped_robots_have_different_hashes(robots):
    hashes = [r.model_hash for r in robots.values()]
    assert len(set(hashes)) == len(hashes)


def test_panda_scout_is_todays_robot_field_by_field():
    new = load_robot()
    assert load_robot("panda_scout").model_hash == new.model_hash == PANDA_SCOUT_HASH
    assert new.urdf_text == urdf_path().read_text() and new.name == "panda_scout"
    old = parse_urdf(urdf_path().read_text())  # the URDF parsed with the Panda's names, no robot file
    assert old.model_hash == PANDA_SCOUT_HASH
    for attr in (
        "T_base_armbase",
        "T_link7_flange",
        "T_flange_tool",
        "q_lower",
        "q_upper",
        "qd_max",
        "tau_max",
    ):
        assert getattr(new, attr).tobytes() == getattr(old, attr).tobytes(), attr
    assert new.base == old.base
    # the home posture: Franka's ready pose, exactly the float64s of the formula
    ready = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
    assert new.q_home.tobytes() == old.q_home.tobytes() == ready.tobytes()
    # each joint's origin and axis as the URDF writes them, parsed independently
    xml = {j.get("name"): j for j in ET.fromstring(new.urdf_text).findall("joint")}
    assert new.arm_joint_names == ARM_JOINTS
    for j, o in zip(new.joints, old.joints, strict=True):
        origin = xml[j.name].find("origin")
        T = make_transform(
            np.array([float(v) for v in origin.get("xyz").split()]),
            np.array([float(v) for v in origin.get("rpy").split()]),
        )
        assert j.T_parent_joint.tobytes() == T.tobytes() == o.T_parent_joint.tobytes(), j.name
        assert j.axis.tobytes() == o.axis.tobytes() == np.array([0.0, 0.0, 1.0]).tobytes()
        assert (j.lower_rad, j.upper_rad, j.velocity_radps, j.effort_nm) == (
            o.lower_rad,
            o.upper_rad,
            o.velocity_radps,
            o.effort_nm,
        )


def test_info_lists_the_shipped_robots(capsys, robots):
    assert main(["info", "--robots", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(ROBOTS) <= set(rows)
    for name, robot in robots.items():
        r = rows[name]
        assert (r["n_joints"], r["base_kind"], r["model_hash"]) == (
            robot.n_joints,
            robot.base.kind,
            robot.model_hash,
        )
        assert r["file"] == str(shipped_robots()[name])


@pytest.mark.parametrize("name", ALL)
def test_info_describes_one_robot(capsys, name):
    assert main(["info", "--robot", name, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (
        out["name"] == name
        and len(out["arm_joints"]) == N_JOINTS[name]
        and out["base"]["kind"] == BASE_KIND[name]
    )


# --- bad robot files ------------------------------------------------------------------------------------


def _panda_file(tmp_path, edit=lambda text: text, urdf_text=None):
    """The Panda-Scout's robot file in tmp_path, edited; its URDF is the packaged one or `urdf_text`."""
    urdf = urdf_path()
    if urdf_text is not None:
        urdf = tmp_path / "robot.urdf"
        urdf.write_text(urdf_text)
    text = (
        shipped_robots()["panda_scout"]
        .read_text()
        .replace('"../robot/panda_scout.urdf"', json.dumps(str(urdf)))
    )
    path = tmp_path / "robot.toml"
    path.write_text(edit(text))
    return path


def test_a_copy_of_the_panda_file_loads_with_the_same_hash(tmp_path):
    assert load_robot(_panda_file(tmp_path)).model_hash == PANDA_SCOUT_HASH


def test_a_joint_without_limits_is_refused_unless_the_file_gives_them(tmp_path):
    root = ET.fromstring(urdf_path().read_text())
    joint = next(j for j in root.findall("joint") if j.get("name") == "panda_joint4")
    joint.remove(joint.find("limit"))
    text = ET.tostring(root, encoding="unicode")
    with pytest.raises(
        SimError, match=r"'panda_joint4' has no lower limit.*arm\.limits\.panda_joint4\.lower_rad"
    ):
        load_robot(_panda_file(tmp_path, urdf_text=text))
    limits = (
        "\n[arm.limits.panda_joint4]\nlower_rad = -3.0718\nupper_rad = -0.0698\n"
        "velocity_radps = 2.175\neffort_nm = 87.0\n"
    )
    robot = load_robot(
        _panda_file(tmp_path, lambda t: t.replace("\n[base]", limits + "\n[base]"), urdf_text=text)
    )
    assert (robot.q_lower[3], robot.q_upper[3], robot.tau_max[3]) == (-3.0718, -0.0698, 87.0)
    model = build_model(robot)  # the limits are written into the URDF MuJoCo compiles
    np.testing.assert_array_equal(model.joint("panda_joint4").range, [-3.0718, -0.0698])


# one edit of the Panda's robot file per row, and the error that names the field and what is valid
BAD_FILES = {
    "missing EE frame": (
        lambda t: t.replace('flange_link = "panda_flange"', 'flange_link = "panda_hand"'),
        r"arm\.flange_link \(the EE frame\) 'panda_hand' is not a link",
    ),
    "unknown base kind": (
        lambda t: t.replace('kind = "skid_steer"', 'kind = "tracked"'),
        r"base\.kind 'tracked' is not a base kind; valid: skid_steer, diff_drive, omni",
    ),
    "unknown key in a table": (
        lambda t: t.replace("mass_kg = 62.0", "mass_kg = 62.0\ncolour = 'yellow'"),
        r"unknown key 'colour' in \[base\]; valid: link, kind",
    ),
    "unknown key at the top": (
        lambda t: "robot_name = 'x'\n" + t,
        r"unknown key 'robot_name' in the top level; valid: name, description",
    ),
    "home posture too short": (
        lambda t: t.replace("home_rad = [0.0, ", "home_rad = ["),
        r"arm\.home_rad must have 7 joint angles",
    ),
    "unknown key in [irm]": (
        lambda t: t + "\n[irm]\nsamples = 1e8\n",
        r"unknown key 'samples' in \[irm\]; valid: angle_res_rad, erode_orientation",
    ),
    "erosion out of range": (
        lambda t: t + "\n[irm]\nerode_orientation = 7\n",
        r"irm\.erode_orientation must be an integer 0 \(off\) to 6",
    ),
    "training data scale of 0": (
        lambda t: t + "\n[irm]\ntrain_data_scale = 0\n",
        r"irm\.train_data_scale must be in \(0, 100\]",
    ),
    "negative orientation bin": (
        lambda t: t + "\n[irm]\nangle_res_rad = -0.1\n",
        r"irm\.angle_res_rad must be in \(0, π/2\] rad",
    ),
    "home posture outside the limits": (
        lambda t: t.replace("home_rad = [0.0, -0.785", "home_rad = [3.0, -0.785"),
        r"arm\.home_rad outside the joint limits: panda_joint1=3.0",
    ),
    "negative planner offset": (
        lambda t: t.replace("offset_m = 0.5", "offset_m = -0.2"),
        r"planner\.offset_m must be >= 0 m, got -0\.2",
    ),
    "unknown planner key": (
        lambda t: t.replace("offset_m = 0.5", "reach_m = 0.5"),
        r"unknown key 'reach_m' in \[planner\]; valid: offset_m",
    ),
}


@pytest.mark.parametrize("case", BAD_FILES)
def test_a_bad_robot_file_is_refused_naming_the_field(tmp_path, case):
    edit, message = BAD_FILES[case]
    original = _panda_file(tmp_path).read_text()
    path = _panda_file(tmp_path, edit)
    assert path.read_text() != original, "the edit matched nothing in the robot file"
    with pytest.raises(SimError, match=message):
        load_robot(path)


def test_unknown_robot_names_list_the_shipped_ones():
    with pytest.raises(
        SimError, match=r"'nope' is not a shipped robot \(fr3_scout, panda_scout, tiago, ur5_omni"
    ):
        load_robot("nope")
    assert main(["info", "--robot", "nope"]) == 2


def test_extract_copies_the_wheels_urdfs_byte_for_byte(tmp_path):
    wheels, out = tmp_path / "wheels", tmp_path / "robots"
    wheels.mkdir()
    wanted = extract.wheel_members()
    assert set(wanted) == {"example-robot-data==6.0.0", "franky-sim==1.0.4"}
    written = []
    for requirement, names in wanted.items():
        dist, version = requirement.split("==")
        with zipfile.ZipFile(wheels / f"{dist.replace('-', '_')}-{version}-0-py3-none-any.whl", "w") as zf:
            for m in sorted(names):
                zf.writestr(m, f"<robot name='r{len(written)}'/>")
                written.append((f"{dist}-{version}", m))
    assert extract.main(["--wheels", str(wheels), "-o", str(out)]) == 0
    for i, (folder, m) in enumerate(written):
        assert (out / folder / m).read_text() == f"<robot name='r{i}'/>"
    assert len(json.loads((out / "manifest.json").read_text())) == len(written)


# --- kinematics per robot ---------------------------------------------------------------------------------


def _configs(robot, n=5):
    rng = np.random.default_rng(20261217)
    q = rng.uniform(robot.q_lower, robot.q_upper, size=(n, robot.n_joints))
    base = rng.uniform([-3.0, -3.0, -np.pi], [3.0, 3.0, np.pi], size=(n, 3))
    return q, base


@pytest.mark.parametrize("name", ALL)
def test_kinematics_match_mujoco_to_1e9(robots, name):
    robot = robots[name]
    kin, model = ArmKinematics(robot), build_model(robot)
    data = mujoco.MjData(model)
    qadr_base, qadr_arm = qpos_index(model, robot)
    _, vadr_arm = dof_index(model, robot)
    site = model.site(EE_SITE).id
    jac_p, jac_r = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for q, base in zip(*_configs(robot), strict=True):
        data.qpos[:] = 0.0
        data.qpos[qadr_arm], data.qpos[qadr_base] = q, base
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jac_p, jac_r, site)
        T_world_armbase = T_world_base(*base) @ robot.T_base_armbase
        T = T_world_armbase @ kin.fk(q)
        np.testing.assert_allclose(T[:3, 3], data.site_xpos[site], atol=1e-9)
        np.testing.assert_allclose(T[:3, :3], data.site_xmat[site].reshape(3, 3), atol=1e-9)
        R, J = T_world_armbase[:3, :3], kin.jacobian(q)
        np.testing.assert_allclose(R @ J[:3], jac_p[:, vadr_arm], atol=1e-9)
        np.testing.assert_allclose(R @ J[3:], jac_r[:, vadr_arm], atol=1e-9)


def _rotation_log(R):
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / 2 if angle < 1e-12 else w * angle / (2 * np.sin(angle))


@pytest.mark.parametrize("name", ALL)
def test_jacobian_and_manipulability_gradient_match_central_differences(robots, name):
    robot = robots[name]
    kin, h = ArmKinematics(robot), 1e-6
    for q in _configs(robot)[0]:
        state = kin.compute(q)
        for i in range(robot.n_joints):
            dq = np.zeros(robot.n_joints)
            dq[i] = h
            Tp, Tm = kin.fk(q + dq), kin.fk(q - dq)
            np.testing.assert_allclose(state.jacobian[:3, i], (Tp[:3, 3] - Tm[:3, 3]) / (2 * h), atol=1e-8)
            np.testing.assert_allclose(
                state.jacobian[3:, i], _rotation_log(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h), atol=1e-8
            )
            dH = (kin.compute(q + dq).manipulability - kin.compute(q - dq).manipulability) / (2 * h)
            assert state.manipulability_grad[i] == pytest.approx(dH, abs=1e-7)


@pytest.mark.parametrize("name", ALL)
def test_kin_command_gives_the_pose_jacobian_and_manipulability(capsys, robots, name):
    robot = robots[name]
    q = robot.q_home
    assert main(["kin", "--robot", name, "--q", ",".join(repr(float(v)) for v in q), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    state = ArmKinematics(robot).compute(q)
    np.testing.assert_array_equal(out["T_armbase_ee"], state.T_armbase_ee)
    np.testing.assert_array_equal(out["jacobian"], state.jacobian)
    assert np.shape(out["jacobian"]) == (6, robot.n_joints)
    assert out["manipulability"] == state.manipulability > 0 and out["outside_joint_limits"] == []
    assert out["jacobian_frame"].startswith(f"arm base ({robot.arm_base_link})")


def test_a_robot_file_is_parsed_once_and_again_when_it_or_its_urdf_changes(tmp_path, monkeypatch):
    from sim.robot import files

    parsed = []
    parse = files._parse_robot_file
    monkeypatch.setattr(files, "_parse_robot_file", lambda *a: parsed.append(a[0]) or parse(*a))
    path = _panda_file(tmp_path, urdf_text=urdf_path().read_text())
    first, second = load_robot(path), load_robot(path)
    assert len(parsed) == 1 and _same_robot(first, second)
    assert first is not second and first.T_base_armbase is not second.T_base_armbase  # copies
    first.T_base_armbase[0, 3] = 99.0  # what one caller does to its robot reaches no other
    assert load_robot(path).T_base_armbase[0, 3] == second.T_base_armbase[0, 3] != 99.0
    assert len(parsed) == 1
    # the URDF changed (a joint's limit): parsed again
    urdf = tmp_path / "robot.urdf"
    urdf.write_text(urdf.read_text().replace('effort="87"', 'effort="86"', 1))
    assert load_robot(path).tau_max[0] == 86.0 and len(parsed) == 2
    # the robot file changed: parsed again
    path.write_text(path.read_text().replace("mass_kg = 62.0", "mass_kg = 61.0"))
    assert load_robot(path).base.mass_kg == 61.0 and len(parsed) == 3
    assert load_robot(path).base.mass_kg == 61.0 and len(parsed) == 3
    # another tool frame is another robot; the same one again is not parsed again
    tool = make_transform(np.array([0.0, 0.0, 0.1]), np.zeros(3))
    assert np.array_equal(load_robot(path, tool).T_flange_tool, tool) and len(parsed) == 4
    assert np.array_equal(load_robot(path, tool).T_flange_tool, tool) and len(parsed) == 4
    # a broken file is refused every time, as before
    path.write_text(path.read_text().replace('kind = "skid_steer"', 'kind = "tracked"'))
    for _ in range(2):
        with pytest.raises(SimError, match="base.kind 'tracked' is not a base kind"):
            load_robot(path)


def _same_robot(a, b) -> bool:
    return a.summary() == b.summary() and a.urdf_text == b.urdf_text
