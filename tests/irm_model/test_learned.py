"""The learned backend: exact gradients, transform invariances, batching, weights files and their refusals."""

import math

import numpy as np
import pytest
import torch

from irm_model.backend import BaseGrid, T_armbase_ee, backend_names, get_backend_class
from irm_model.errors import IrmError
from irm_model.learned import (
    WEIGHTS_FORMAT,
    LearnedBackend,
    armbase_pose,
    load_weights,
    read_info,
    save_weights,
)
from irm_model.network import MLP_BLOCK_ROWS, IrmNet, NetConfig, encode, fourier_freqs
from irm_model.voxel import matrix_from_quat
from sim.robot import load_robot

ROBOT = load_robot()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_pairs(rng: np.random.Generator, K: int) -> tuple[np.ndarray, np.ndarray]:
    """EE poses around a base near the origin, random orientations; base poses near it."""
    q = rng.normal(size=(K, 4))
    T = np.tile(np.eye(4), (K, 1, 1))
    T[:, :3, :3] = matrix_from_quat(q / np.linalg.norm(q, axis=1, keepdims=True))
    T[:, :3, 3] = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.3], size=(K, 3))
    b = np.stack((rng.uniform(-0.5, 0.5, K), rng.uniform(-0.5, 0.5, K), rng.uniform(-np.pi, np.pi, K)), 1)
    return T, b


@pytest.fixture(scope="module")
def net() -> IrmNet:
    torch.manual_seed(3)
    n = IrmNet(NetConfig(hidden=32, depth=2, n_freqs=3))
    # a random init is nearly flat: scale the output layer so scores vary in [0, 1]
    with torch.no_grad():
        n.mlp[-1].weight.mul_(8.0)
    return n.eval()


@pytest.fixture(scope="module")
def backend64(net: IrmNet) -> LearnedBackend:
    return LearnedBackend(_copy(net), dtype=torch.float64)


def _copy(net: IrmNet) -> IrmNet:
    out = IrmNet(net.config)
    out.load_state_dict(net.state_dict())
    return out.eval()


def test_registered_as_learned():
    assert "learned" in backend_names()
    assert get_backend_class("learned") is LearnedBackend


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradient_matches_finite_differences(backend64, seed):
    rng = np.random.default_rng(seed)
    T, b = random_pairs(rng, 40)
    s, g = backend64.score_and_grad(T, b)
    assert s.shape == (40,) and g.shape == (40, 3)
    assert np.abs(g).max() > 1e-3  # not a flat net: the check below means something
    h = 1e-6
    fd = np.empty_like(g)
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        fd[:, j] = (backend64.score(T, b + d) - backend64.score(T, b - d)) / (2 * h)
    np.testing.assert_allclose(g, fd, atol=1e-7, rtol=1e-5)
    np.testing.assert_allclose(s, backend64.score(T, b), atol=1e-12)


def test_gradient_near_the_joint1_axis(backend64):
    # EE right above the arm base: the azimuth is undefined there, the encoding must stay smooth
    T = np.eye(4)
    b = np.array([[0.0, 0.0, 0.3]])
    T_ba = ROBOT.T_base_armbase
    p_arm = T_ba[:3, 3] + np.array([1e-4, -2e-4, 0.5])
    c, s = np.cos(0.3), np.sin(0.3)
    T[:3, 3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ p_arm
    _, g = backend64.score_and_grad(T[None], b)
    h = 1e-6
    fd = [
        (backend64.score(T[None], b + h * e) - backend64.score(T[None], b - h * e))[0] / (2 * h)
        for e in np.eye(3)
    ]
    np.testing.assert_allclose(g[0], fd, atol=1e-6)
    assert np.all(np.isfinite(g))


def test_score_invariant_under_a_common_planar_motion(backend64):
    # moving the world (EE and base together) by a planar rigid motion changes nothing
    rng = np.random.default_rng(5)
    T, b = random_pairs(rng, 30)
    th, tx, ty = 0.7, 1.5, -2.0
    M = np.eye(4)
    M[:2, :2] = [[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]
    M[:2, 3] = (tx, ty)
    b2 = b.copy()
    b2[:, :2] = b[:, :2] @ M[:2, :2].T + (tx, ty)
    b2[:, 2] = b[:, 2] + th
    np.testing.assert_allclose(backend64.score(M @ T, b2), backend64.score(T, b), atol=1e-9)


def test_torch_transform_matches_the_interface_helper():
    rng = np.random.default_rng(7)
    T, b = random_pairs(rng, 20)
    R, p = armbase_pose(torch.as_tensor(T), torch.as_tensor(b), torch.as_tensor(ROBOT.T_base_armbase))
    ref = T_armbase_ee(ROBOT.T_base_armbase, T, b)
    np.testing.assert_allclose(R.numpy(), ref[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(p.numpy(), ref[:, :3, 3], atol=1e-12)


def test_encoding_is_continuous_in_rotation():
    # a rotation by ε about any axis moves every feature by O(ε): no wrap-around like Euler angles
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4))
    R = matrix_from_quat(q / np.linalg.norm(q, axis=1, keepdims=True))
    eps = 1e-4
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dR = matrix_from_quat(np.array([[math.cos(eps / 2), *(math.sin(eps / 2) * axis)]]))[0]
    p = torch.as_tensor(rng.uniform(-0.7, 0.7, size=(200, 3)))
    f = fourier_freqs(3)
    a = encode(torch.as_tensor(R), p, f)
    b_ = encode(torch.as_tensor(R @ dR), p, f)
    assert (a - b_).abs().max().item() < 50 * eps


def test_batching_and_slice_agree_with_score(net):
    be = LearnedBackend(_copy(net))
    rng = np.random.default_rng(2)
    T, b = random_pairs(rng, 64)
    s_all = be.score(T, b)
    s_one = np.array([be.score(T[i], b[i])[0] for i in range(0, 64, 9)])
    np.testing.assert_allclose(s_all[::9], s_one, atol=1e-6)
    assert np.all((s_all >= 0) & (s_all <= 1))
    grid = BaseGrid.around(0.2, -0.1, size_m=0.5, resolution_m=0.1, nyaw=4)
    sl = be.slice(T[0], grid)
    assert sl.shape == (grid.nx, grid.ny, grid.nyaw)
    np.testing.assert_allclose(sl.reshape(-1), be.score(T[0], grid.poses()), atol=1e-6)
    assert be.reach_probability(T, b).shape == (64,)


def test_bad_queries_are_refused(net):
    be = LearnedBackend(_copy(net))
    T = np.eye(4)
    with pytest.raises(IrmError, match="finite"):
        be.score(T[None], np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(IrmError, match="expected T_world_ee"):
        be.score_and_grad(np.eye(3)[None], np.zeros((1, 3)))


def test_weights_round_trip_with_metadata(net, tmp_path):
    path = tmp_path / "w.safetensors"
    n = save_weights(
        net,
        path,
        robot_hash=ROBOT.model_hash,
        train_config={"lr": 1e-3},
        metrics={"f1": 0.99},
        dtype=torch.float32,
    )
    assert n == path.stat().st_size
    info = read_info(path)
    assert info.robot_hash == ROBOT.model_hash and info.net_config == net.config
    assert info.train_config == {"lr": 1e-3} and info.metrics == {"f1": 0.99}
    be = LearnedBackend(path)
    ref = LearnedBackend(_copy(net))
    T, b = random_pairs(np.random.default_rng(4), 16)
    np.testing.assert_allclose(be.score(T, b), ref.score(T, b), atol=1e-6)
    assert be.file_bytes() == n
    # float16 storage: half the size, nearly the same scores
    n16 = save_weights(net, tmp_path / "w16.safetensors", robot_hash=ROBOT.model_hash)
    assert n16 < 0.6 * n
    np.testing.assert_allclose(
        LearnedBackend(tmp_path / "w16.safetensors").score(T, b), ref.score(T, b), atol=2e-2
    )


def test_bad_weights_files_are_refused_with_a_clear_message(net, tmp_path):
    with pytest.raises(IrmError, match="not found"):
        LearnedBackend(tmp_path / "missing.safetensors")
    # for a robot, the command that makes its weights
    with pytest.raises(
        IrmError, match=r"not found \(train them with `irmpc irm train --robot panda_scout`\)"
    ):
        load_weights(tmp_path / "missing.safetensors", robot=ROBOT)
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    with pytest.raises(IrmError, match="corrupt"):
        LearnedBackend(corrupt)
    good = tmp_path / "good.safetensors"
    save_weights(net, good, robot_hash=ROBOT.model_hash)
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[:-100])
    with pytest.raises(IrmError, match="corrupt"):
        LearnedBackend(truncated)
    other = tmp_path / "other.safetensors"
    save_weights(net, other, robot_hash="0123456789abcdef")
    with pytest.raises(IrmError, match="robot model '0123456789abcdef'.*retrain"):
        LearnedBackend(other)
    bad_net = _copy(net)
    with torch.no_grad():
        bad_net.mlp[0].weight[0, 0] = float("nan")
    nan_file = tmp_path / "nan.safetensors"
    save_weights(bad_net, nan_file, robot_hash=ROBOT.model_hash)
    with pytest.raises(IrmError, match="non-finite"):
        load_weights(nan_file)
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"x": torch.zeros(2)}, str(foreign), metadata={"format": "something-else"})
    with pytest.raises(IrmError, match=WEIGHTS_FORMAT):
        LearnedBackend(foreign)
    meta = read_info(good)
    assert meta.net_config == net.config  # the metadata gives back the very config


def test_cuda_is_refused_clearly_where_there_is_none(net):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: see test_cuda_matches_cpu")
    with pytest.raises(IrmError, match="CUDA"):
        LearnedBackend(_copy(net), device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(net):
    cpu, gpu = LearnedBackend(_copy(net)), LearnedBackend(_copy(net), device="cuda")
    T, b = random_pairs(np.random.default_rng(6), 50)
    s0, g0 = cpu.score_and_grad(T, b)
    s1, g1 = gpu.score_and_grad(T, b)
    np.testing.assert_allclose(s1, s0, atol=1e-5)
    np.testing.assert_allclose(g1, g0, atol=1e-3)
    grid = BaseGrid.around(0.0, 0.0, size_m=0.4, resolution_m=0.1, nyaw=4)
    np.testing.assert_allclose(gpu.slice(T[0], grid), cpu.slice(T[0], grid), atol=1e-5)


def test_reach_gate_says_unreachable_far_beyond_the_arm():
    torch.manual_seed(0)
    n = IrmNet(NetConfig(hidden=8, depth=1, n_freqs=1, reach_m=1.0, shoulder_z_m=0.333))
    with torch.no_grad():
        n.mlp[-1].bias.fill_(6.0)  # the bare net says "reachable" everywhere
    R = torch.eye(3).expand(3, 3, 3)
    p = torch.tensor([[0.5, 0.0, 0.333], [1.05, 0.0, 0.333], [0.0, 1.6, 0.333]])
    reach, _ = n.predict(R, p)
    assert reach[0] > 0.99 and reach[2] < 1e-6
    assert 1e-6 < reach[1] < reach[0]  # a smooth ramp, not a cliff


@pytest.mark.parametrize(("axis_xy_m", "hidden"), [((0.0, 0.0), 16), ((-0.06, 0.02), 24), ((0.0, 0.0), 128)])
def test_values_only_forward_is_the_autograd_forward(axis_xy_m, hidden):
    """IrmNet._forward_values (no autograd: slices, centroid lattices, in blocks of rows) gives forward's
    values. On this project's machines they are the same bits (make demo's tables reproduce); that rests on
    the BLAS's GEMM and SiLU's vector loop splitting rows alike, which another CPU need not do, so the test
    holds them to float32 rounding."""
    torch.manual_seed(5)
    cfg = NetConfig(
        hidden=hidden, depth=2, n_freqs=2, ref_point_ee_m=(0.0, 0.0, -0.107), reach_m=0.9, axis_xy_m=axis_xy_m
    )
    n = IrmNet(cfg).eval()
    T, _ = random_pairs(np.random.default_rng(6), 3 * MLP_BLOCK_ROWS + 77)  # 3 blocks, the last one longer
    R = torch.as_tensor(T[:, :3, :3], dtype=torch.float32)
    p = torch.as_tensor(T[:, :3, 3], dtype=torch.float32)
    with torch.enable_grad():
        ref = n(R.clone().requires_grad_(True), p.clone().requires_grad_(True)).detach()
    with torch.inference_mode():
        got = n(R, p)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)


def test_bench_figures(net, tmp_path):
    from services.bench.irm_learned import learned_figures

    path = tmp_path / "w.safetensors"
    save_weights(net, path, robot_hash=ROBOT.model_hash, metrics={"test": {"f1": 0.5, "score_mae": 0.1}})
    fig = learned_figures(weights_path=path)
    assert {"slice_ms", "queries_per_s", "horizon_grad_ms", "file_bytes"} <= set(fig)
    assert (
        fig["file_bytes"] == path.stat().st_size and fig["horizon_steps"] == 30 and fig["trained_f1"] == 0.5
    )
    assert fig["slice_ms"] > 0 and fig["queries_per_s"] > 0 and fig["horizon_grad_ms"] > 0
    assert "not found" in learned_figures(weights_path=tmp_path / "none.safetensors")["error"]
