"""The IRM service's pure core: answers, the grid fallback and its reasons, switches, bad queries."""

import math

import numpy as np
import pytest
import torch

from irm_model.errors import IrmError
from irm_model.grid import GridBackend, GridMap
from irm_model.learned import LearnedBackend, save_weights
from irm_model.network import IrmNet, NetConfig
from irm_model.sampling import build_grid
from schemas import irmpc_pb2 as pb
from services.errors import ServicesError
from services.irm.core import CentroidSpec, CoreConfig, IrmServiceCore, MapSpec
from services.irm.messages import answer_query, poses_to_matrices
from services.planning.irm_guide import BackendIrm
from sim.robot import load_robot
from tests.maps import tiny_build_config

ROBOT = load_robot()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def grid() -> GridBackend:
    torch.manual_seed(0)
    cfg = tiny_build_config(200_000)
    return GridBackend(GridMap.from_build(build_grid(cfg), ROBOT.model_hash), ROBOT)


@pytest.fixture(scope="module")
def net() -> IrmNet:
    torch.manual_seed(1)
    n = IrmNet(NetConfig(hidden=16, depth=1, n_freqs=2))
    with torch.no_grad():
        n.mlp[-1].bias.fill_(3.0)  # mostly "reachable, good": centroids have weight everywhere
    return n


def learned_loader(net: IrmNet):
    def load() -> LearnedBackend:
        out = IrmNet(net.config)
        out.load_state_dict(net.state_dict())
        return LearnedBackend(out, robot=ROBOT)

    return load


def horizon(K: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A straight EE path pointing down, 0.6 m ahead of a base driving along x."""
    T = np.tile(np.eye(4), (K, 1, 1))
    T[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:, 0, 3] = 0.8 + 0.05 * np.arange(K)
    T[:, 2, 3] = 0.6
    b = np.zeros((K, 3))
    b[:, 0] = 0.05 * np.arange(K)
    return T, b


def core_with(grid, loader, requested="learned", **cfg) -> IrmServiceCore:
    return IrmServiceCore(grid, loader, requested, robot_hash=ROBOT.model_hash, config=CoreConfig(**cfg))


def test_learned_answers_score_gradient_and_centroid(grid, net):
    core = core_with(grid, learned_loader(net))
    T, b = horizon()
    res = core.answer(T, b, 0.3)
    assert (res.backend, res.status, res.fallback_reason) == ("learned", "ok", "")
    learned = core.backend("learned")
    s, g = learned.score_and_grad(T, b)
    np.testing.assert_allclose(res.score, s)
    np.testing.assert_allclose(res.grad, g)
    spec = CentroidSpec()
    ref = BackendIrm(learned, 0.3, spec.sigma_yaw_rad, spec.half_m, spec.n_xy, spec.half_yaw_rad, spec.n_yaw)
    np.testing.assert_allclose(res.centroid, ref.centroid(T, b))
    assert res.map is None and res.compute_ms > 0
    assert core.counters()["answers/learned"] == 1


def test_grid_answers_when_asked(grid, net):
    core = core_with(grid, learned_loader(net), "grid")
    T, b = horizon()
    res = core.answer(T, b, 0.3)
    assert (res.backend, res.status) == ("grid", "ok")
    np.testing.assert_allclose(res.score, grid.score(T, b))


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        ("missing", "not found"),
        ("corrupt", "corrupt"),
        ("other_robot", "robot model 'ffffffffffffffff'"),
        ("nan", "non-finite"),
    ],
)
def test_bad_weights_fall_back_to_the_grid_and_say_why(grid, net, tmp_path, make, reason):
    path = tmp_path / "w.safetensors"
    if make == "corrupt":
        path.write_bytes(b"\x00" * 64)
    elif make == "other_robot":
        save_weights(net, path, robot_hash="ffffffffffffffff")
    elif make == "nan":
        bad = IrmNet(net.config)
        bad.load_state_dict(net.state_dict())
        with torch.no_grad():
            bad.mlp[-1].bias[0] = float("nan")
        save_weights(bad, path, robot_hash=ROBOT.model_hash)
    core = core_with(grid, lambda: LearnedBackend(path, robot=ROBOT))
    assert core.requested == "learned" and core.active == "grid"
    assert reason in core.fallback_reason
    T, b = horizon()
    res = core.answer(T, b, 0.3)
    assert res.backend == "grid" and res.status == "degraded"
    assert reason in res.fallback_reason and "learned backend unavailable" in res.fallback_reason


def test_non_finite_output_at_run_time_is_answered_by_the_grid(grid, net):
    core = core_with(grid, learned_loader(net))
    with torch.no_grad():
        core.backend("learned").net.mlp[0].weight[0, 0] = float("nan")
    T, b = horizon()
    res = core.answer(T, b, 0.3)
    assert res.backend == "grid" and res.status == "degraded"
    assert "non-finite" in res.fallback_reason
    np.testing.assert_allclose(res.score, grid.score(T, b))
    assert core.active == "grid" and core.counters()["fallbacks"] == 1
    assert core.answer(T, b, 0.3).backend == "grid"


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Slow:
    """Wraps a backend; each score_and_grad advances the fake clock by `delay_s`."""

    def __init__(self, inner, clock: FakeClock, delay_s: float) -> None:
        self.inner, self.clock, self.delay_s = inner, clock, delay_s
        self.name, self.robot_hash = inner.name, inner.robot_hash

    def score_and_grad(self, T, b):
        self.clock.t += self.delay_s
        return self.inner.score_and_grad(T, b)

    def score(self, T, b):
        return self.inner.score(T, b)


def test_missing_the_latency_budget_in_a_row_falls_back(grid, net):
    clock = FakeClock()
    slow = Slow(learned_loader(net)(), clock, 0.0)
    core = IrmServiceCore(
        grid,
        lambda: slow,
        "learned",
        robot_hash=ROBOT.model_hash,
        config=CoreConfig(latency_budget_ms=20.0, latency_strikes=3),
        clock=clock,
    )
    T, b = horizon()
    slow.delay_s = 0.05
    assert core.answer(T, b, 0.3).backend == "learned"
    assert core.answer(T, b, 0.3).backend == "learned"
    slow.delay_s = 0.001  # a fast answer resets the strikes
    assert core.answer(T, b, 0.3).backend == "learned"
    slow.delay_s = 0.05
    backends = [core.answer(T, b, 0.3).backend for _ in range(4)]
    assert backends == ["learned", "learned", "learned", "grid"]
    assert "latency budget" in core.fallback_reason and "20 ms" in core.fallback_reason
    assert core.counters()["latency_misses"] == 5


def test_a_budget_of_0_never_falls_back_however_slow_the_answers(grid, net):
    """Lockstep runs pass --latency-budget-ms 0: the learned backend answers whatever the machine's load."""
    clock = FakeClock()
    slow = Slow(learned_loader(net)(), clock, 10.0)  # 10 s per answer
    core = IrmServiceCore(
        grid,
        lambda: slow,
        "learned",
        robot_hash=ROBOT.model_hash,
        config=CoreConfig(latency_budget_ms=0.0, latency_strikes=1),
        clock=clock,
    )
    T, b = horizon()
    assert [core.answer(T, b, 0.3).backend for _ in range(4)] == ["learned"] * 4
    assert core.counters()["latency_misses"] == 0 and not core.fallback_reason


def test_switch_changes_the_next_answer(grid, net):
    core = core_with(grid, learned_loader(net))
    T, b = horizon()
    seq = [core.answer(T, b, 0.3).backend]
    assert core.switch("grid") == "grid"
    seq.append(core.answer(T, b, 0.3).backend)
    assert core.switch("learned") == "learned"
    seq.append(core.answer(T, b, 0.3).backend)
    assert seq == ["learned", "grid", "learned"]
    assert core.counters()["switches"] == 2
    with pytest.raises(ServicesError, match="valid: learned, grid"):
        core.switch("neural")
    assert core.active == "learned" and core.counters()["switches_refused"] == 1


class SwitchesWhileAnswering:
    """A learned backend that, once armed, makes the core switch to the grid in the middle of an answer
    (as a BackendSwitch arriving on the service's other thread would)."""

    def __init__(self, backend: LearnedBackend) -> None:
        self.backend, self.core, self.armed = backend, None, False

    def __getattr__(self, name: str):
        return getattr(self.backend, name)

    def score_and_grad(self, *args, **kwargs):
        if self.armed:
            self.armed = False
            self.core.switch("grid")
        return self.backend.score_and_grad(*args, **kwargs)


def test_an_answer_in_flight_at_a_switch_is_ok_or_says_why(grid, net):
    # before: the in-flight answer came back "degraded" with an empty fallback_reason
    wrapper = SwitchesWhileAnswering(learned_loader(net)())
    core = core_with(grid, lambda: wrapper)
    wrapper.core, wrapper.armed = core, True
    T, b = horizon()
    res = core.answer(T, b, 0.3)
    assert res.backend == "learned" and core.requested == "grid"
    assert (res.status, res.fallback_reason) == ("ok", "")  # the backend asked for when it started answered
    nxt = core.answer(T, b, 0.3)
    assert (nxt.backend, nxt.status, nxt.fallback_reason) == ("grid", "ok", "")


def test_switch_to_unavailable_learned_keeps_the_grid(grid, tmp_path):
    core = core_with(grid, lambda: LearnedBackend(tmp_path / "nope.safetensors", robot=ROBOT), "grid")
    assert core.active == "grid" and core.fallback_reason == ""
    assert core.switch("learned") == "grid"
    assert core.requested == "learned" and "not found" in core.fallback_reason
    assert core.answer(*horizon(), 0.3).status == "degraded"


def test_no_backend_at_all_is_an_error_at_start(tmp_path):
    with pytest.raises(ServicesError, match="no IRM backend can answer"):
        IrmServiceCore(
            None,
            lambda: LearnedBackend(tmp_path / "nope.safetensors", robot=ROBOT),
            robot_hash=ROBOT.model_hash,
            grid_error="no map",
        )


def test_bad_queries_get_an_error_result_and_the_core_goes_on(grid, net):
    core = core_with(grid, learned_loader(net))
    T, b = horizon()
    Tn = T.copy()
    Tn[2, 0, 3] = np.nan
    res = core.answer(Tn, b, 0.3)
    assert res.status == "error" and res.backend == "" and len(res.score) == 0
    assert "non-finite" in res.fallback_reason and "[2]" in res.fallback_reason
    assert "length" in core.answer(T, b[:3], 0.3).fallback_reason
    assert "sigma_m" in core.answer(T, b, 0.0).fallback_reason
    assert "empty horizon" in core.answer(T[:0], b[:0], 0.3).fallback_reason
    skew = T.copy()
    skew[0, :3, :3] *= 2.0
    assert "orthonormal" in core.answer(skew, b, 0.3).fallback_reason
    assert core.answer(T, b, 0.3).status == "ok"  # the learned backend is still the one answering
    assert core.active == "learned" and core.counters()["errors"] == 5


def query_msg(T: np.ndarray, b: np.ndarray, **kw) -> pb.IrmQuery:
    q = pb.IrmQuery(robot_hash=ROBOT.model_hash, sigma_m=0.3, **kw)
    q.header.seq, q.header.sim_time_ns = 7, 123_000_000
    from irm_model.ik import _quat

    quats = _quat(torch.as_tensor(T[:, :3, :3])).numpy()
    for Tk, qk in zip(T, quats, strict=True):
        q.T_world_ee.add(x=Tk[0, 3], y=Tk[1, 3], z=Tk[2, 3], qw=qk[0], qx=qk[1], qy=qk[2], qz=qk[3])
    q.base_x.extend(b[:, 0])
    q.base_y.extend(b[:, 1])
    q.base_yaw.extend(b[:, 2])
    return q


def test_query_message_round_trip_and_map(grid, net):
    core = core_with(grid, learned_loader(net), "grid")
    T, b = horizon()
    q = query_msg(T, b, want_map=True, map_radius_m=0.5)
    np.testing.assert_allclose(poses_to_matrices(list(q.T_world_ee)), T, atol=1e-12)
    ans = answer_query(core, q)
    assert ans.backend == "grid" and ans.status == "ok" and ans.robot_hash == ROBOT.model_hash
    assert ans.query_seq == 7 and ans.header.sim_time_ns == 123_000_000
    np.testing.assert_allclose(ans.score, grid.score(T, b))
    assert len(ans.grad_yaw) == len(ans.centroid_x) == 6
    g = ans.map
    assert g.nx == g.ny == 10 and g.nyaw == 1 and len(g.cells) == 100
    # cells[(iy * nx + ix)] is the best yaw at the cell centre (x0 + (ix + 0.5) res, y0 + (iy + 0.5) res)
    ix, iy = 7, 2
    x, y = g.x0 + (ix + 0.5) * g.resolution, g.y0 + (iy + 0.5) * g.resolution
    yaws = -np.pi + 2 * np.pi / 16 * np.arange(16)
    best = grid.score(T[0], np.stack((np.full(16, x), np.full(16, y), yaws), 1)).max()
    assert g.cells[iy * g.nx + ix] == pytest.approx(best, abs=1e-6)


def test_query_messages_that_are_refused(grid, net):
    core = core_with(grid, learned_loader(net))
    T, b = horizon()
    q = query_msg(T, b)
    q.robot_hash = "0000000000000000"
    ans = answer_query(core, q)
    assert ans.status == "error" and "robot model 0000000000000000" in ans.fallback_reason
    q = query_msg(T, b)
    del q.base_yaw[-1]
    assert "one per horizon step" in answer_query(core, q).fallback_reason
    q = query_msg(T, b)
    q.T_world_ee[1].qw = q.T_world_ee[1].qx = q.T_world_ee[1].qy = q.T_world_ee[1].qz = 0.0
    assert "non-finite" in answer_query(core, q).fallback_reason
    q = query_msg(T, b)
    q.base_x[0] = float("nan")
    ans = answer_query(core, q)
    assert ans.status == "error" and "step(s) [0]" in ans.fallback_reason and len(ans.score) == 0


def test_learned_loader_errors_other_than_irm_are_reasons_too(grid):
    def broken():
        raise IrmError("weights for another net")

    core = core_with(grid, broken)
    assert core.active == "grid" and "weights for another net" in core.fallback_reason


@pytest.mark.parametrize(
    ("field", "K", "sigma_m", "radius_m", "text"),
    [
        ("map_radius_m", 6, 0.3, 20.0, "map_radius_m = 20 m exceeds the limit 3 m"),
        ("map_radius_m", 6, 0.3, math.inf, "map_radius_m = inf m exceeds the limit 3 m"),
        ("steps", 201, 0.3, 1.0, "steps = 201 (EE and base poses) exceeds the limit 200"),
        ("sigma_m", 6, 50.0, 1.0, "sigma_m = 50 m exceeds the limit 5 m"),
    ],
)
def test_a_query_beyond_a_limit_gets_an_error_naming_field_value_and_limit(
    grid, field, K, sigma_m, radius_m, text
):
    core = core_with(grid, None, "grid")
    T, b = horizon(K)
    res = core.answer(T, b, sigma_m, want_map=True, map_radius_m=radius_m)
    assert res.status == "error" and text in res.fallback_reason and res.map is None
    assert core.counters()[f"limit/{field}"] == 1 and core.counters()["errors"] == 1
    # the same through the message path, refused before its arrays are built
    q = pb.IrmQuery(sigma_m=sigma_m, want_map=True, map_radius_m=radius_m, robot_hash=ROBOT.model_hash)
    for k in range(K):
        q.T_world_ee.add(x=float(T[k, 0, 3]), z=float(T[k, 2, 3]), qx=1.0)
        q.base_x.append(float(b[k, 0]))
        q.base_y.append(0.0)
        q.base_yaw.append(0.0)
    ans = answer_query(core, q)
    assert ans.status == "error" and text in ans.fallback_reason and not ans.map.cells
    assert core.counters()[f"limit/{field}"] == 2


def test_a_map_finer_than_its_cell_limit_allows_is_refused_and_the_mpc_s_queries_are_within_limits(grid):
    core = core_with(grid, None, "grid")
    T, b = horizon(20)  # the MPC's horizon
    assert core.answer(T, b, 0.3, want_map=True, map_radius_m=1.0).status == "ok"  # its defaults
    big = core_with(grid, None, "grid", map=MapSpec(resolution_m=0.01))
    res = big.answer(T, b, 0.3, want_map=True, map_radius_m=1.0)
    assert (
        res.status == "error"
        and "map of 40000 cells" in res.fallback_reason
        and "limit 10000" in res.fallback_reason
    )
    far = T.copy()
    far[:, 0, 3] = 1e9
    res = core.answer(far, b, 0.3)
    assert res.status == "error" and "1e+09 m exceeds the limit 10000 m" in res.fallback_reason


def test_poses_to_matrices_kernel_is_the_numpy_conversion_bit_for_bit():
    from irm_model.voxel import matrix_from_quat

    rng = np.random.default_rng(3)
    K = 40
    q = rng.normal(size=(K, 4)) * rng.uniform(0.1, 3, (K, 1))  # not normalized: the conversion normalizes
    q[5] = 0.0  # a zero quaternion: NaN rotation
    p = rng.normal(size=(K, 3))
    poses = [
        pb.Pose(x=a[0], y=a[1], z=a[2], qw=b[0], qx=b[1], qy=b[2], qz=b[3]) for a, b in zip(p, q, strict=True)
    ]
    n = np.linalg.norm(q, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        qn = np.where(n > 1e-9, q / n, np.nan)
    want = np.zeros((K, 4, 4))
    want[:, :3, :3], want[:, :3, 3], want[:, 3, 3] = matrix_from_quat(qn), p, 1.0
    np.testing.assert_array_equal(poses_to_matrices(poses), want)
    assert poses_to_matrices([]).shape == (0, 4, 4)
