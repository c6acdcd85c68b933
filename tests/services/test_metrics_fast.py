"""compute_figures' whole-run arithmetic against the code it replaces: the slice's best from the bounds of
its (r, z) columns (`_bounded_slice_best`), the EE errors of every state at once (`_ee_errors`) and an
LSPB's reference at every state's time at once (`_reference_poses`), all to the bit; `clean_states`'
reasons in the order a state-by-state pass meets them, and the states in tick order (`_in_order_already`)
and the task times of a torque for every state (`_task_times_s`) found at once as state by state."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from irm_model.backend import BaseGrid
from irm_model.grid import GridBackend, UnreachableWarning
from irm_model.voxel import matrix_from_quat
from schemas import irmpc_pb2 as pb
from services.experiments import metrics
from sim.errors import SimError
from sim.robot import load_robot
from sim.scenario import load_scenario
from sim.trajectory import Trajectory, Waypoint, rotation_error

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ROBOT = load_robot()


def _poses(rng: np.random.Generator) -> list[np.ndarray]:
    """EE poses of every scenario, moved about (some out of reach: an all-zero slice)."""
    poses = []
    for name in ("linear", "spray", "inspection"):
        sc = load_scenario(name, ROBOT)
        poses += [sc.trajectory.sample_world_T(t) for t in np.linspace(0.0, sc.duration_s, 6)]
    for T in list(poses):
        moved = T.copy()
        moved[:3, 3] += rng.normal(0.0, [0.3, 0.3, 0.4])
        poses.append(moved)
    high = poses[0].copy()
    high[2, 3] += 3.0  # above every column of the map
    return [*poses, high]


def _lattice(T: np.ndarray) -> BaseGrid:
    return BaseGrid.around(
        T[0, 3], T[1, 3], metrics.IRM_RATIO_SLICE_M, metrics.IRM_RATIO_RES_M, metrics.IRM_RATIO_NYAW
    )


def test_the_bounded_best_of_a_slice_is_the_whole_slices_best_to_the_bit(small_map_path):
    grid = GridBackend.from_file(small_map_path, ROBOT)
    poses = _poses(np.random.default_rng(7))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnreachableWarning)
        want = [float(grid.slice(T, _lattice(T)).max()) for T in poses]
    assert 0.0 in want and max(want) > 0.0  # both kinds of slice are covered
    # the last best guides the first poses scored; any guess gives the same best: too high (nothing
    # scored first), too low (most poses scored first), none (the first slice of a map)
    for guess in (None, 2.0, 0.0, 0.5):
        for T, best in zip(poses, want, strict=True):
            metrics._LAST_BEST.pop(grid, None)
            if guess is not None:
                metrics._LAST_BEST[grid] = guess
            assert metrics._bounded_slice_best(grid, T, _lattice(T)) == best
    metrics._LAST_BEST.pop(grid, None)
    assert [metrics._bounded_slice_best(grid, T, _lattice(T)) for T in poses] == want  # the guess chained


def _tiago_grid() -> GridBackend:
    """A small map of the Tiago: joint 1 off the arm base's axis, a reference point off the flange."""
    from irm_model.grid import GridMap
    from irm_model.sampling import BuildConfig, build_grid

    try:
        robot = load_robot("tiago")
    except SimError as exc:  # its URDF comes out of a wheel (`make robots`)
        pytest.skip(str(exc))
    cfg = BuildConfig(
        samples=200_000, seed=0, angle_res_rad=math.pi / 4, azimuth_bins=32, compile=False, progress=False
    )
    return GridBackend(GridMap.from_build(build_grid(cfg, robot), robot.model_hash), robot)


def test_the_bounded_best_is_the_slices_also_off_the_axis_and_at_any_orientation():
    grid = _tiago_grid()
    assert grid.map.spec.has_axis_offset and np.count_nonzero(grid.map.spec.ref_point_ee_m) > 1
    rng = np.random.default_rng(5)
    reached = 0
    for _ in range(40):
        q = rng.normal(size=4)
        T = np.eye(4)
        T[:3, :3] = matrix_from_quat((q / np.linalg.norm(q))[None])[0]
        T[:3, 3] = rng.normal([0.0, 0.0, 1.0], [1.0, 1.0, 0.4])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UnreachableWarning)
            want = float(grid.slice(T, _lattice(T)).max())
        assert metrics._bounded_slice_best(grid, T, _lattice(T)) == want
        reached += want > 0.0
    assert reached > 20


def test_a_columns_bound_is_the_best_cell_of_the_column(small_map_path):
    grid = GridBackend.from_file(small_map_path, ROBOT)
    spec = grid.map.spec
    bounds = metrics._column_best(grid)
    column = grid.map.cells // spec.n_orientations
    want = np.zeros(spec.nr * spec.nz)
    np.maximum.at(want, column, grid.map.score.astype(np.float64).max(axis=1))
    assert np.array_equal(bounds[1:-1, 1:-1].ravel(), want)
    assert not bounds[0].any() and not bounds[-1].any() and not bounds[:, 0].any() and not bounds[:, -1].any()


def test_the_ee_errors_of_all_states_are_the_scalar_codes_to_the_bit():
    sc = load_scenario("spray", ROBOT)
    rng = np.random.default_rng(3)
    t_s = np.sort(rng.uniform(0.0, sc.duration_s, 400))
    ee = np.empty((len(t_s), 7))
    for i, t in enumerate(t_s):
        pos, quat = sc.trajectory.sample_lists(float(t))[:2]
        q = np.array(quat) + rng.normal(0.0, 0.05, 4) * (i % 3 != 0)  # every third exactly on the path
        q *= -1.0 if i % 4 == 1 else 1.0  # either hemisphere
        ee[i] = (*(np.array(pos) + rng.normal(0.0, 0.01, 3)), *q)
    pos_err, rot_err = metrics._ee_errors(sc, t_s, ee)
    for i, t in enumerate(t_s):  # compute_figures' loop before
        ref_pos, ref_quat = sc.trajectory.sample_lists(t_s[i])[:2]
        d = np.array([ref_pos[0] - ee[i, 0], ref_pos[1] - ee[i, 1], ref_pos[2] - ee[i, 2]])
        e = rotation_error(np.array(ref_quat), ee[i, 3:])
        assert pos_err[i] == math.sqrt(d.dot(d)), t
        assert rot_err[i] == math.sqrt(e.dot(e)), t
    assert (rot_err[::3] == 0.0).any()  # the zero-rotation branch of the log was taken


def _state(tick: int, q: list[float]) -> pb.RobotState:
    m = pb.RobotState(tick=tick)
    m.header.sim_time_ns = tick * 1_000_000
    m.q.extend(q)
    m.T_world_ee.qw = 1.0
    return m


@pytest.mark.parametrize("nan_first", [True, False])
def test_clean_states_counts_its_reasons_in_the_order_it_meets_them(nan_first):
    n = ROBOT.n_joints
    short, nan = _state(1, [0.0] * (n - 1)), _state(2, [math.nan] + [0.0] * (n - 1))
    states = [_state(0, [0.0] * n), *((nan, short) if nan_first else (short, nan)), _state(3, [0.0] * n)]
    states.append(_state(3, [0.1] * n))  # a duplicate tick: the first recorded is kept
    kept, skipped = metrics.clean_states(states, n, max_tick=5)
    assert [s.tick for s in kept] == [0, 3] and kept[1].q[0] == 0.0
    order = ["non_finite", "q_length"] if nan_first else ["q_length", "non_finite"]
    assert list(skipped.items()) == [(order[0], 1), (order[1], 1), ("duplicate_tick", 1)]


def test_pairs_scored_a_few_at_a_time_score_as_one_by_one_to_the_bit(small_map_path):
    grid = GridBackend.from_file(small_map_path, ROBOT)
    rng = np.random.default_rng(11)
    Ts = _poses(rng)
    Ts = [Ts[i] for i in rng.integers(0, len(Ts), 300)]
    # bases around each EE pose, where the arm reaches (a score > 0) and where it does not
    bases = [
        (T[0, 3] + rng.normal(0, 0.5), T[1, 3] + rng.normal(0, 0.5), rng.uniform(-np.pi, np.pi)) for T in Ts
    ]
    one_by_one = [float(grid.score(T[None], np.array([b]))[0]) for T, b in zip(Ts, bases, strict=True)]
    assert sum(s > 0 for s in one_by_one) > 30
    assert metrics._scores_at(grid, Ts, bases) == one_by_one


def _columns(torques: list[pb.ArmTorque], paused: bool = True) -> metrics.TorqueTimes:
    return metrics.TorqueTimes(
        [m.for_tick for m in torques],
        [m.task_time_ns for m in torques],
        [m.task_paused for m in torques] if paused else None,
    )


def test_torque_columns_give_the_figures_of_the_messages():
    ms = 1_000_000
    states = [_state(k, [0.0] * ROBOT.n_joints) for k in range(12)]
    states[11].task_time_ns = 8 * ms
    every = [pb.ArmTorque(for_tick=k, task_time_ns=k * ms) for k in range(12)]
    # a gap (3..5), a paused stretch, a repeated tick (the first counts), none after 9
    gaps = [
        pb.ArmTorque(for_tick=k, task_time_ns=(k - 2 * (k > 5)) * ms, task_paused=k in (6, 7))
        for k in range(10)
    ]
    gaps = [m for m in gaps if m.for_tick not in (3, 4, 5)] + [pb.ArmTorque(for_tick=2, task_time_ns=99 * ms)]
    for torques in (every, gaps, []):
        want = metrics.task_times_s(states, torques)
        assert np.array_equal(metrics.task_times_s(states, _columns(torques)), want)
        assert metrics._paused_ticks(states, _columns(torques)) == metrics._paused_ticks(states, torques)
    assert (
        metrics._paused_ticks(states, gaps) == 2 and metrics._paused_ticks(states, _columns(gaps, False)) == 0
    )
    assert np.array_equal(metrics.task_times_s(states, every), np.arange(12) * ms * 1e-9)  # the fast path
    assert not metrics.TorqueTimes([], []) and metrics.TorqueTimes([0], [0])  # as a list of them


def test_the_row_maxima_of_float16_scores_on_their_bits_are_numpys():
    rng = np.random.default_rng(2)
    score = rng.uniform(0.0, 1.0, (500, 64)).astype(np.float16)
    score[rng.uniform(size=score.shape) < 0.5] = 0.0
    score[:3] = np.float16(6e-8)  # subnormals
    score[3] = 0.0
    assert np.array_equal(metrics._row_max_float16(score), score.max(axis=1))
    signed = score.copy()
    signed[4, :] = -0.5  # a sign bit: compared by value
    signed[5, 0] = -0.0
    assert np.array_equal(metrics._row_max_float16(signed), signed.max(axis=1))


def _lspb(n_waypoints: int, blend_s: float, rng: np.random.Generator) -> Trajectory:
    times = np.cumsum(rng.uniform(2.2 * blend_s, 4.0 * blend_s, n_waypoints)) - 3.0 * blend_s
    quat = np.array([0.0, 1.0, 0.0, 0.0])  # one orientation: the compiled (vectorized) kind
    return Trajectory(
        [Waypoint(float(t), rng.normal(0.0, 0.5, 3), quat) for t in times], "lspb", blend_s=blend_s
    )


def test_an_lspb_sampled_at_every_time_at_once_is_sampled_time_by_time_to_the_bit():
    rng = np.random.default_rng(5)
    trajectories = [load_scenario("linear", ROBOT).trajectory, _lspb(2, 0.5, rng), _lspb(7, 0.3, rng)]
    for trajectory in trajectories:
        table = trajectory.compiled_table()
        assert table is not None
        tb, centres = table[0], table[9::4]
        t0, t1 = trajectory.t_start_s, trajectory.t_end_s
        edges = np.concatenate([centres - 0.5 * tb, centres, centres + 0.5 * tb])  # each ramp's branches
        t_s = np.concatenate([np.linspace(t0 - 1.0, t1 + 1.0, 2001), edges, rng.uniform(t0, t1, 500)])
        got = metrics._reference_poses(trajectory, t_s)
        want = np.array([(*pos, *quat) for pos, quat, *_ in map(trajectory.sample_lists, t_s.tolist())])
        assert got.shape == want.shape and got.tobytes() == want.tobytes()
    spray = load_scenario("spray", ROBOT).trajectory  # not compiled: time by time
    assert spray.compiled_table() is None
    t_s = np.linspace(-0.5, spray.t_end_s + 0.5, 300)
    want = np.array([(*pos, *quat) for pos, quat, *_ in map(spray.sample_lists, t_s.tolist())])
    assert metrics._reference_poses(spray, t_s).tobytes() == want.tobytes()


def _tick_order(ticks: list[int], sim_ns: list[int], max_tick: int | None) -> tuple[list[int] | None, dict]:
    skipped: dict[str, int] = {}

    def skip(reason: str) -> None:
        skipped[reason] = skipped.get(reason, 0) + 1

    return metrics._in_tick_order(ticks, sim_ns, max_tick, skip), skipped


@pytest.mark.parametrize(
    ("ticks", "sim_ns", "max_tick", "in_order"),
    [
        ([0, 1, 2, 3], [0, 10, 20, 30], None, True),
        ([0, 1, 2, 3], [0, 10, 20, 30], 3, True),
        ([], [], 5, True),
        ([0], [0], None, True),
        ([5, 6, 9], [50, 60, 90], None, True),  # a recording's later part
        ([0, 1, 2, 3], [0, 10, 20, 30], 2, False),  # one past the run's end
        ([0, 1, 1, 2], [0, 10, 10, 20], None, False),  # a tick twice
        ([0, 2, 1, 3], [0, 20, 10, 30], None, False),  # out of order
        ([0, 1, 2, 3], [0, 10, 21, 30], None, False),  # off the run's clock
        ([0, 1, 2, 3], [5, 10, 20, 30], None, False),  # tick 0 not at 0
        ([0, 1, 2], [0, 10, 30], None, False),  # two tick lengths
        ([0, 2**63 + 1], [0, 10], None, False),  # far off: not as int64
    ],
)
def test_states_found_in_tick_order_at_once_are_those_the_state_by_state_pass_keeps_as_they_are(
    ticks, sim_ns, max_tick, in_order
):
    fast = metrics._in_order_already(
        np.array(ticks, dtype=np.uint64), np.array(sim_ns, dtype=np.int64), max_tick
    )
    assert fast == in_order
    if fast:
        assert _tick_order(ticks, sim_ns, max_tick) == (None, {})


def test_task_times_of_a_torque_for_every_state_at_once_are_those_of_the_loop():
    ms = 1_000_000
    cases = [
        ([0, 1, 2, 3], [0, 1 * ms, 2 * ms, 3 * ms]),  # at once
        ([0, 1, 1, 2], [0, 1 * ms, 5 * ms, 2 * ms]),  # a tick twice: the first torque counts
        ([0, 1, 2, 3], [0, 1 * ms, 0, 3 * ms]),  # one without a task time (an old recording)
        ([0, 1, 2, 3], [-1, 1 * ms, 2 * ms, 3 * ms]),
        ([3, 4, 5], [3 * ms, 3 * ms, 4 * ms]),  # paused, then on
    ]
    for ticks, task_ns in cases:
        states = [_state(k, [0.0] * ROBOT.n_joints) for k in ticks]
        messages = [pb.ArmTorque(for_tick=k, task_time_ns=t) for k, t in zip(ticks, task_ns, strict=True)]
        want = metrics.task_times_s(states, messages)
        got = metrics._task_times_s(ticks, [k * ms for k in ticks], [0] * len(ticks), _columns(messages))
        assert got.tobytes() == want.tobytes(), (ticks, task_ns)
