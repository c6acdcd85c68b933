"""The IRM for any robot (#18): the batched kinematics, a tiny map and the IK of each shipped robot.

The maps here are tiny (5e5 samples at 10 cm, π/4 and 32 azimuth bins: ~2 s each), so the tests check
what holds at any size: the map is the robot's (its own FK poses fall in it, the world-frame lookup is the
arm-base one), 6 joints go through as 6, and a map of one robot is refused for another, naming both.
The issue's IK figures (>= 95 % / <= 5 %) need a map at the default resolution: `irmpc irm build --robot R
--ik-agreement 1000` reports them.
"""

import dataclasses
import importlib.util
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from irm_model.dataset import DatasetConfig, make_dataset
from irm_model.errors import IrmError
from irm_model.grid import GridBackend, GridMap
from irm_model.ik import IkConfig, IkSolver
from irm_model.network import N_BASE_FEATURES, IrmNet, NetConfig, encode
from irm_model.sampling import build_grid
from irm_model.storage import load_grid, save_grid
from irm_model.train import TrainConfig, reach_bound_m, train
from irm_model.voxel import VoxelSpec, matrix_from_quat
from sim.batch_kinematics import BatchKinematics
from sim.errors import SimError
from sim.kinematics import ArmKinematics, T_world_base
from sim.robot import load_robot, shipped_robots
from sim.robot.files import wheel_urdf_path
from tests.maps import tiny_build_config

ROBOTS = ("panda_scout", "ur5_omni", "tiago")
N_JOINTS = {"panda_scout": 7, "ur5_omni": 6, "tiago": 7}
TINY = tiny_build_config(500_000, seed=4, azimuth_bins=32, threads=1)
# main before the IRM took n joints: its BatchKinematics is the Panda's reference, bit for bit
SEVEN_JOINT_COMMIT = "9c8197a"
REPO = Path(__file__).resolve().parents[2]
TINY_COUNTS = ("voxel", "near", "boundary", "boundary_near", "far", "outside")


def _extracted(name: str) -> bool:
    urdf = tomllib.loads(shipped_robots()[name].read_text())["urdf"]
    return "wheel" not in urdf or wheel_urdf_path(urdf["wheel"], urdf["member"]).is_file()


ALL = [
    pytest.param(n, marks=pytest.mark.skipif(not _extracted(n), reason="`make robots` has not run"), id=n)
    for n in ROBOTS
]


@pytest.fixture(scope="module")
def robots():
    return {n: load_robot(n) for n in ROBOTS if _extracted(n)}


@pytest.fixture(scope="module")
def tiny_maps(robots):
    return {n: GridMap.from_build(build_grid(TINY, r), r.model_hash) for n, r in robots.items()}


def _poses(R: torch.Tensor, p: torch.Tensor) -> np.ndarray:
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R.double().numpy(), p.double().numpy()
    return T


@pytest.mark.parametrize("name", ALL)
def test_batch_kinematics_is_arm_kinematics(name, robots):
    robot = robots[name]
    batch = BatchKinematics(robot, dtype=torch.float64)
    single = ArmKinematics(robot)
    q = batch.sample(20, torch.Generator().manual_seed(1))
    assert q.shape == (20, N_JOINTS[name])
    state = batch.compute(q)
    assert state.jacobian.shape == (20, 6, N_JOINTS[name])
    for i in range(len(q)):
        ref = single.compute(q[i].numpy())
        T = _poses(state.R_armbase_ee[i : i + 1], state.p_armbase_ee[i : i + 1])[0]
        np.testing.assert_allclose(T, ref.T_armbase_ee, atol=1e-9)
        np.testing.assert_allclose(state.jacobian[i].numpy(), ref.jacobian, atol=1e-9)
        assert float(state.manipulability[i]) == pytest.approx(ref.manipulability, abs=1e-9)


def test_batch_kinematics_refuses_another_joint_count(robots):
    if "ur5_omni" not in robots:
        pytest.skip("`make robots` has not run")
    with pytest.raises(SimError, match=r"\(B, 6\).*ur5_omni has 6 arm joints"):
        BatchKinematics(robots["ur5_omni"]).compute(torch.zeros(3, 7))


def _module_at(commit: str, path: str, name: str):
    """The module `path` as of `commit`, loaded as `name`, or None outside a git checkout holding it."""
    try:
        text = subprocess.run(
            ["git", "show", f"{commit}:{path}"],
            cwd=REPO,
            capture_output=True,
            check=True,
            text=True,
            timeout=10,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    spec = importlib.util.spec_from_loader(name, loader=None)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclass-like NamedTuples resolve their module
    exec(compile(text, f"{commit}:{path}", "exec"), module.__dict__)
    return module


def _seven_joint_module():
    """sim/batch_kinematics.py as of SEVEN_JOINT_COMMIT (None outside a checkout holding it)."""
    return _module_at(SEVEN_JOINT_COMMIT, "sim/batch_kinematics.py", "batch_kinematics_7")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_panda_batch_kinematics_bit_for_bit(dtype, robots):
    old = _seven_joint_module()
    if old is None:
        pytest.skip(f"commit {SEVEN_JOINT_COMMIT} is not in this checkout")
    robot = robots["panda_scout"]
    new_kin = BatchKinematics(robot, dtype=dtype, chunk=700)
    old_kin = old.BatchKinematics(robot, dtype=dtype, chunk=700)
    q_new = new_kin.sample(2000, torch.Generator().manual_seed(3))
    q_old = old_kin.sample(2000, torch.Generator().manual_seed(3))
    assert torch.equal(q_new, q_old)
    for a, b in zip(new_kin.compute(q_new), old_kin.compute(q_old), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("name", ALL)
def test_tiny_map_is_the_robots(name, robots, tiny_maps):
    robot, grid_map = robots[name], tiny_maps[name]
    assert len(grid_map.cells) > 1000 and grid_map.n_occupied_voxels > 0
    assert grid_map.meta["robot"] == name
    assert grid_map.spec.has_axis_offset == (name == "tiago")  # the Tiago's joint 1 is off its arm base's z
    # fresh FK poses (not the build's samples) fall in the map
    kin = BatchKinematics(robot, dtype=torch.float64)
    R, p = kin.fk(kin.sample(2000, torch.Generator().manual_seed(9)))
    T_armbase_ee = _poses(R, p)
    s = grid_map.score_armbase(T_armbase_ee)
    assert np.mean(s > 0) > 0.95
    # the backend's world-frame lookup (the MPC's) is the arm-base lookup, base pose by base pose
    rng = np.random.default_rng(2)
    bases = np.column_stack((rng.uniform(-1, 1, 2000), rng.uniform(-1, 1, 2000), rng.uniform(-3, 3, 2000)))
    T_world_ee = np.stack(
        [T_world_base(*b) @ robot.T_base_armbase @ T for b, T in zip(bases, T_armbase_ee, strict=True)]
    )
    np.testing.assert_array_equal(GridBackend(grid_map, robot).score(T_world_ee, bases), s)


@pytest.mark.parametrize("name", ALL)
def test_ik_reaches_the_maps_fk_poses_with_n_joints(name, robots):
    robot = robots[name]
    kin = BatchKinematics(robot, dtype=torch.float64)
    R, p = kin.fk(kin.sample(40, torch.Generator().manual_seed(5)))
    res = IkSolver(robot, IkConfig(n_seeds=8)).solve(_poses(R, p), seed=1)
    assert res.q.shape == (40, N_JOINTS[name])
    # reachable by construction: the reach bound must not call them hopeless (joint 2 circles joint 1's
    # axis on the UR5 and the Tiago), and DLS from 8 seeds finds nearly all
    assert np.all(np.isfinite(res.pos_err_m)) and res.success.mean() >= 0.9


def test_a_map_of_one_robot_is_refused_for_another_naming_both(robots, tiny_maps, tmp_path):
    if not {"ur5_omni", "tiago"} <= set(robots):
        pytest.skip("`make robots` has not run")
    path = save_grid(tiny_maps["ur5_omni"], tmp_path / "grid-ur5_omni.npz")
    assert load_grid(path, robot=robots["ur5_omni"]).meta["robot"] == "ur5_omni"
    ur5, tiago = robots["ur5_omni"].model_hash, robots["tiago"].model_hash
    both = rf"robot model {ur5} \(ur5_omni\).* {tiago} \(tiago\).*--robot tiago"
    with pytest.raises(IrmError, match=both):
        load_grid(path, robot=robots["tiago"])
    with pytest.raises(IrmError, match=both):
        GridBackend(tiny_maps["ur5_omni"], robots["tiago"])
    with pytest.raises(IrmError, match=both):
        GridBackend.from_file(path, robots["tiago"])


def test_learned_weights_of_one_robot_are_refused_for_another_naming_both(robots, tmp_path):
    if not {"ur5_omni", "tiago"} <= set(robots):
        pytest.skip("`make robots` has not run")
    from irm_model.learned import LearnedBackend, save_weights
    from irm_model.network import IrmNet, NetConfig

    path = tmp_path / "learned-ur5_omni.safetensors"
    ur5 = robots["ur5_omni"]
    save_weights(IrmNet(NetConfig(hidden=16, depth=1)), path, robot_hash=ur5.model_hash, robot_name=ur5.name)
    assert LearnedBackend(path, robot=ur5).info.robot_name == "ur5_omni"
    both = rf"robot model '{ur5.model_hash}' \(ur5_omni\).*'{robots['tiago'].model_hash}' \(tiago\)"
    with pytest.raises(IrmError, match=both + ".*--robot tiago"):
        LearnedBackend(path, robot=robots["tiago"])


def test_joint_1_must_turn_about_the_vertical(robots):
    robot = robots["panda_scout"]
    j1 = robot.joints[0]
    tilted = np.array(j1.T_parent_joint)
    tilted[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # joint 1 about the arm base's y
    bad = dataclasses.replace(
        robot, joints=(dataclasses.replace(j1, T_parent_joint=tilted), *robot.joints[1:])
    )
    with pytest.raises(IrmError, match=r"\(panda_joint1\) of panda_scout.*vertical.*valid: \[0, 0, 1\]"):
        VoxelSpec.for_robot(bad)


# the learned IRM of any robot: the net's encoding is about joint 1's axis, from the map (#18)
NET_BEFORE_AXIS_COMMIT = "fa50288"  # main before the net took joint 1's axis: the Panda's reference


def _random_poses(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    R = torch.as_tensor(matrix_from_quat(q.numpy()))
    return R.float(), (torch.rand(n, 3, generator=g) * 2 - 1)


def test_net_encoding_is_symmetric_about_joint_1s_axis_off_the_arm_base(robots, tiny_maps):
    """The Tiago's joint 1 sits 0.16 m off its arm base's z: turning a pose about that axis must leave the
    net's (r, z, R_az) features and its reach-gate distance as they are (about the arm base's z, as the net
    encoded before, the Tiago's map is not symmetric: the net had to learn the offset from (cos φ, sin φ))."""
    if "tiago" not in robots:
        pytest.skip("`make robots` has not run")
    spec = tiny_maps["tiago"].spec
    data = make_dataset(tiny_maps["tiago"], DatasetConfig(**{f"n_{k}": 500 for k in TINY_COUNTS}, seed=1))
    net = train(
        data,
        NetConfig(hidden=8, depth=1, n_freqs=2),
        TrainConfig(epochs=1, calib_ik_n=0, progress=False, time_budget_s=0),
        robot_hash=robots["tiago"].model_hash,
    ).net
    assert net.config.axis_xy_m == spec.axis_xy_m and spec.has_axis_offset
    assert NetConfig.from_dict(net.config.to_dict()) == net.config  # the weights file keeps the axis
    R, p = _random_poses(256, 2)
    theta = 1.1
    Rz = torch.tensor(
        [[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]]
    ).float()
    a = torch.tensor([*spec.axis_xy_m, 0.0]).float()
    R2, p2 = Rz @ R, (p - a) @ Rz.T + a  # the pose turned about joint 1's axis
    f1 = encode(R, p, net.freqs, net.ref_point, net.axis_xy, net.config.shoulder_z_m)
    f2 = encode(R2, p2, net.freqs, net.ref_point, net.axis_xy, net.config.shoulder_z_m)
    n_sym = N_BASE_FEATURES * (1 + 2 * net.config.n_freqs)  # all but the (cos φ, sin φ) pass-through
    torch.testing.assert_close(f2[:, :n_sym], f1[:, :n_sym], atol=2e-5, rtol=0)
    c1, c2 = (p + R @ net.ref_point - net.shoulder), (p2 + R2 @ net.ref_point - net.shoulder)
    torch.testing.assert_close(c2.norm(dim=1), c1.norm(dim=1), atol=1e-5, rtol=0)
    # the gate's bound is the map's reach about that axis: within the lattice's radius about it
    assert net.config.reach_m == reach_bound_m(data) and 0 < net.config.reach_m <= spec.r_max_m


def _network_before_axis():
    """irm_model/network.py as of NET_BEFORE_AXIS_COMMIT (None outside a checkout holding it)."""
    return _module_at(NET_BEFORE_AXIS_COMMIT, "irm_model/network.py", "network_before_axis")


def test_panda_net_bit_for_bit_with_joint_1_on_the_arm_base_z():
    """An arm with joint 1 on its arm base's z (the Panda, the UR5) gets the net of before, to the bit:
    same config in the weights file, same logits and gradients (float32: training and the backends)."""
    old = _network_before_axis()
    if old is None:
        pytest.skip(f"commit {NET_BEFORE_AXIS_COMMIT} is not in this checkout")
    # the Panda's net as irm train configures it from its map (shoulder_z_m: the lattice's mid height)
    cfg = dict(ref_point_ee_m=(0.0, 0.0, -0.107), reach_m=0.8792623327153458, shoulder_z_m=0.3330000000000001)
    torch.manual_seed(0)
    net_old = old.IrmNet(old.NetConfig(**cfg))
    torch.manual_seed(0)
    net_new = IrmNet(NetConfig(**cfg))
    assert net_new.config.to_dict() == net_old.config.to_dict()
    R, p = _random_poses(4096, 3)
    outs = []
    for net in (net_old, net_new):
        Rg, pg = R.clone().requires_grad_(), p.clone().requires_grad_()
        logits = net(Rg, pg)
        outs.append((logits, *torch.autograd.grad(logits.square().sum(), [Rg, pg, *net.parameters()])))
    for a, b in zip(*outs, strict=True):
        assert torch.equal(a, b)
