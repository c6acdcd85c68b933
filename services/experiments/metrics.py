"""Metrics of one run, computed from its recording (the bytes the bus carried), not from any service's claims.

EE errors are against the scenario's trajectory at each state's sim time; manipulability and the smallest
singular value of J come from the recorded joint angles through `ArmKinematics`; collisions are the
contact episodes the sim reported (`RobotState.contacts`), so a planner can not hide them.
"""

from __future__ import annotations

import math
import weakref
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from irm_model.backend import BaseGrid
from schemas import irmpc_pb2 as pb
from services.sim.core import true_base_pose, true_fields
from services.stats import median_p99
from sim.kinematics import ArmKinematics
from sim.robot import Robot
from sim.scenario import Scenario

# A joint is "near its limit" inside this fraction of its range from either end.
NEAR_LIMIT_FRACTION = 0.05
# `success`: completed, no collision, EE RMS error below this [m] (the spray / inspection criterion).
SUCCESS_EE_RMS_M = 0.005
# The IRM ratio (score at the actual base pose / best score of the slice for the desired EE pose): sampled
# this often [s], over a slice of this size [m] around the EE, at this resolution [m] and yaw count.
IRM_RATIO_EVERY_S = 0.25
IRM_RATIO_SLICE_M = 3.0
IRM_RATIO_RES_M = 0.05
IRM_RATIO_NYAW = 32


@dataclass
class TimeSeries:
    """Per-state series of a run (sim time [s]), decimated for figures."""

    t_s: list[float] = field(default_factory=list)
    ee_pos_err_m: list[float] = field(default_factory=list)
    manipulability: list[float] = field(default_factory=list)
    base_x_m: list[float] = field(default_factory=list)
    base_y_m: list[float] = field(default_factory=list)


@dataclass
class RunFigures:
    """The figures of one run (JSON and CSV columns)."""

    scenario: str
    planner: str
    seed: int
    ticks: int
    sim_time_s: float
    completed: bool
    ee_pos_rms_m: float
    ee_pos_max_m: float
    ee_rot_rms_rad: float
    ee_rot_max_rad: float
    manip_mean: float
    manip_min: float
    sigma_min_mean: float
    sigma_min_min: float
    near_limit_fraction: float
    base_path_m: float
    collisions: int
    contact_ticks: int
    arm_hold_ticks: int
    base_hold_ticks: int
    solve_ms_median: float
    solve_ms_p99: float
    plan_fallbacks: dict[str, int]
    irm_backends: dict[str, int]
    success: bool
    irm_ratio_mean: float | None = None  # see irm_score_ratio; None when no voxel map was given
    irm_ratio_min: float | None = None
    fidelity: str = "ideal"  # the sim's fidelity profile (sim/fidelity.py); the figures are of the truth
    # states whose torque says the task was paused (a service it needs was down): 0 in a run without faults;
    # a paused task holds the EE still, so its small EE error says nothing about tracking
    task_paused_ticks: int = 0
    # samples left out, by reason (see clean_states; the recording's undecodable and rejected ones too)
    skipped_samples: dict[str, int] = field(default_factory=dict)
    no_data_reason: str | None = None  # why there are no figures (success false); None when there are

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class StateColumns:
    """What the figures read of a run's RobotState messages, as columns in the states' order: an
    in-process run records these instead of a message per tick (services/experiments/inproc.py); the
    figures take either, with the same values to the bit (every field is a double or an integer)."""

    tick: np.ndarray  # (n,) uint64
    sim_time_ns: np.ndarray  # (n,) int64, header.sim_time_ns
    # (n, joints + 10) float64: true q [rad], base (x m, y m, yaw rad), EE pose (x, y, z m, qw, qx, qy, qz)
    truth: np.ndarray
    contacts: np.ndarray  # (n,) int64
    arm_holding: np.ndarray  # (n,) bool
    base_holding: np.ndarray  # (n,) bool
    task_time_ns: np.ndarray  # (n,) int64: the sim's echo of the newest torque's task time
    fidelity: str = ""  # the first state's fidelity profile

    def __post_init__(self) -> None:
        n = len(self.tick)
        if self.truth.ndim != 2 or self.truth.shape[0] != n or self.truth.shape[1] < 10:
            raise ValueError(
                f"StateColumns.truth needs ({n}, joints + 10) values (one row per state), got {self.truth.shape}"
            )
        for name in ("sim_time_ns", "contacts", "arm_holding", "base_holding", "task_time_ns"):
            shape = np.shape(getattr(self, name))
            if shape != (n,):
                raise ValueError(f"StateColumns.{name} needs {n} values (one per state), got shape {shape}")

    def __len__(self) -> int:
        return len(self.tick)

    def rows(self, index: list[int] | np.ndarray) -> StateColumns:
        """The states of `index` (row numbers), in its order."""
        return StateColumns(
            self.tick[index],
            self.sim_time_ns[index],
            self.truth[index],
            self.contacts[index],
            self.arm_holding[index],
            self.base_holding[index],
            self.task_time_ns[index],
            self.fidelity,
        )


def clean_states(
    states: list[pb.RobotState], n_joints: int, max_tick: int | None = None
) -> tuple[list[pb.RobotState], dict[str, int]]:
    """The states a run's figures are computed from, in tick order, and how many were left out by
    reason: `q_length` (not `n_joints` true joint angles), `non_finite` (NaN or inf in the true q, base
    or EE pose),
    `inconsistent_time` (sim time is not tick × the run's tick length: not one of the sim's states),
    `tick_out_of_range` (a tick past `max_tick`, the run's last: a stray state far ahead),
    `duplicate_tick` (a tick already kept: a sim resumed from its checkpoint simulates a few again; the
    first one recorded is kept). States that came out of order (a cache fetch logs them late) are put
    back in order, not left out."""
    kept, _, skipped = _clean_messages(states, n_joints, max_tick)
    return kept, skipped


def _clean_messages(
    states: list[pb.RobotState], n_joints: int, max_tick: int | None = None
) -> tuple[list[pb.RobotState], StateColumns, dict[str, int]]:
    """`clean_states`, and the columns of the states kept (their truth read once: true q, base pose and
    EE pose of each, or the measured fields where a state has no truth)."""
    skipped: dict[str, int] = {}

    def skip(reason: str, n: int = 1) -> None:
        if n:
            skipped[reason] = skipped.get(reason, 0) + n

    whole: list[pb.RobotState] = []
    values: list[float] = []  # the rows, one after another (one flat list: the cheapest to make an array)
    add = values.extend
    whole_at: list[int] = []  # each whole state's place among `states` (for the order of the reasons)
    first_short: int | None = None
    for i, s in enumerate(states):
        # what the figures use: the sim's truth (services/sim/core.true_*; the measured fields without it)
        q, base, p = true_fields(s)
        if len(q) != n_joints:
            skip("q_length")
            if first_short is None:
                first_short = i
        else:
            whole.append(s)
            whole_at.append(i)
            add(q)
            add(base)
            add((p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz))
    truth = np.array(values, dtype=np.float64).reshape(len(whole), n_joints + 10)
    finite = np.isfinite(truth).all(axis=1)  # math.isfinite of every value, in one test
    if not finite.all():
        bad = np.flatnonzero(~finite)
        n_short = skipped.pop("q_length", 0)
        # the reasons in the order a state-by-state pass meets them (the figures' JSON keeps it)
        if first_short is not None and first_short < whole_at[bad[0]]:
            skip("q_length", n_short)
            skip("non_finite", len(bad))
        else:
            skip("non_finite", len(bad))
            skip("q_length", n_short)
        whole = [s for s, ok in zip(whole, finite.tolist(), strict=True) if ok]
        truth = truth[finite]
    ticks = [s.tick for s in whole]
    sim_ns = [s.header.sim_time_ns for s in whole]
    out = _in_tick_order(ticks, sim_ns, max_tick, skip)
    if out is not None:
        whole, truth = [whole[i] for i in out], truth[out]
        ticks, sim_ns = [ticks[i] for i in out], [sim_ns[i] for i in out]
    columns = StateColumns(
        np.array(ticks, dtype=np.uint64),
        np.array(sim_ns, dtype=np.int64),
        truth,
        np.array([s.contacts for s in whole], dtype=np.int64),
        np.array([s.arm_holding for s in whole], dtype=bool),
        np.array([s.base_holding for s in whole], dtype=bool),
        np.array([s.task_time_ns for s in whole], dtype=np.int64),
        whole[0].fidelity if whole else "",
    )
    return whole, columns, skipped


def _clean_columns(columns: StateColumns, max_tick: int | None = None) -> tuple[StateColumns, dict[str, int]]:
    """`clean_states` of states recorded as columns (every one has its joints: no `q_length`)."""
    skipped: dict[str, int] = {}

    def skip(reason: str, n: int = 1) -> None:
        if n:
            skipped[reason] = skipped.get(reason, 0) + n

    finite = np.isfinite(columns.truth).all(axis=1)
    if not finite.all():
        skip("non_finite", int(np.count_nonzero(~finite)))
        columns = columns.rows(np.flatnonzero(finite))
    if _in_order_already(columns.tick, columns.sim_time_ns, max_tick):
        return columns, skipped
    out = _in_tick_order(columns.tick.tolist(), columns.sim_time_ns.tolist(), max_tick, skip)
    return (columns if out is None else columns.rows(out)), skipped


def _in_order_already(tick: np.ndarray, sim_ns: np.ndarray, max_tick: int | None) -> bool:
    """Whether `_in_tick_order` keeps every state as it is (returns None, skips none), tested on the
    columns at once: ticks strictly increasing, within max_tick, each sim time tick × one tick length.
    False where that is not so or not sure (the states then go through `_in_tick_order`)."""
    if len(tick) == 0:
        return True
    if int(tick.max()) >= 2**62:  # far off any run's clock: not as int64
        return False
    ticks = tick.astype(np.int64)
    if (max_tick is not None and int(ticks[-1]) > max_tick) or not (np.diff(ticks) > 0).all():
        return False
    moving = ticks > 0
    if moving.any():  # the run's tick length: what every state says here (the most common one)
        lengths = sim_ns[moving] // ticks[moving]
        dt_ns = int(lengths[0])
        if not (lengths == dt_ns).all() or not (sim_ns == ticks * dt_ns).all():
            return False
    return True


def _in_tick_order(
    ticks: list[int], sim_ns: list[int], max_tick: int | None, skip: Callable[[str], None]
) -> list[int] | None:
    """The states (their `ticks` and `sim_ns` [ns]) kept, as indices in tick order, the others given to
    `skip` with their reason (`clean_states`' last three); None: all of them, in order already."""
    # the run's tick length: what most states say (a stray state can not change it)
    lengths = Counter(t_ns // tick for t_ns, tick in zip(sim_ns, ticks, strict=True) if tick > 0)
    dt_ns = lengths.most_common(1)[0][0] if lengths else None
    kept: list[int] = []
    for i, (tick, t_ns) in enumerate(zip(ticks, sim_ns, strict=True)):
        if dt_ns is not None and t_ns != tick * dt_ns:
            skip("inconsistent_time")
        elif max_tick is not None and tick > max_tick:
            skip("tick_out_of_range")
        else:
            kept.append(i)
    kept.sort(key=ticks.__getitem__)  # stable: of two with one tick, the first recorded comes first
    out: list[int] = []
    for i in kept:
        if out and ticks[out[-1]] == ticks[i]:
            skip("duplicate_tick")
        else:
            out.append(i)
    return None if out == list(range(len(ticks))) else out


def no_figures(scenario: str, planner: str, seed: int, reason: str, skipped: dict[str, int]) -> RunFigures:
    """The figures of a run that has none to give (no usable state): success false, `no_data_reason`."""
    nan_free = 0.0  # JSON has no NaN: zeros, with the reason saying they mean nothing
    return RunFigures(
        scenario=scenario,
        planner=planner,
        seed=seed,
        ticks=0,
        sim_time_s=nan_free,
        completed=False,
        ee_pos_rms_m=nan_free,
        ee_pos_max_m=nan_free,
        ee_rot_rms_rad=nan_free,
        ee_rot_max_rad=nan_free,
        manip_mean=nan_free,
        manip_min=nan_free,
        sigma_min_mean=nan_free,
        sigma_min_min=nan_free,
        near_limit_fraction=nan_free,
        base_path_m=nan_free,
        collisions=0,
        contact_ticks=0,
        arm_hold_ticks=0,
        base_hold_ticks=0,
        solve_ms_median=nan_free,
        solve_ms_p99=nan_free,
        plan_fallbacks={},
        irm_backends={},
        success=False,
        skipped_samples=dict(skipped),
        no_data_reason=reason,
    )


@dataclass(frozen=True)
class TorqueTimes:
    """What the figures read of a run's ArmTorque messages, as columns in the messages' order: their
    `for_tick`, `task_time_ns` and `task_paused` (None: never paused). An in-process run records these
    instead of a message per tick; the figures take either."""

    for_tick: list[int]
    task_time_ns: list[int]
    task_paused: list[bool] | None = None

    def __len__(self) -> int:  # as the list of messages: empty is false
        return len(self.for_tick)


def task_times_s(states: list[pb.RobotState], torques: list[pb.ArmTorque] | TorqueTimes | None) -> np.ndarray:
    """The task time [s] of each state: the `task_time_ns` of the arm's torque for its tick (the
    reference the arm tracked then: sim time less every pause, services/arm/core.TaskClock). A tick
    without a torque (the arm was down, or its states did not reach it) lies between two that have one,
    a and b: its task time runs on from a's with sim time but never past b's (when the task stood still
    in between, it stands still there too); after the last torque it runs on with sim time, but never past
    the states' own `task_time_ns` (the sim's echo of the newest torque's: an arm down to the run's end
    paused the task); before the first: sim time. Torques without the field (recordings from before it)
    count as none."""
    ticks = [int(s.tick) for s in states]
    sim_ns = [int(s.header.sim_time_ns) for s in states]
    return _task_times_s(ticks, sim_ns, [int(s.task_time_ns) for s in states], torques)


def _task_times_s(
    ticks: list[int],
    sim_ns: list[int],
    echo_ns: list[int] | np.ndarray,
    torques: list[pb.ArmTorque] | TorqueTimes | None,
) -> np.ndarray:
    """`task_times_s` of states given as columns: their ticks, sim times [ns] and `task_time_ns` echoes."""
    if isinstance(torques, TorqueTimes) and torques.for_tick == ticks and ticks:
        # a torque for every state, one each (ticks strictly increasing): what the loop below finds, at once
        tick = np.array(ticks, dtype=np.int64)
        task_ns = np.array(torques.task_time_ns, dtype=np.int64).reshape(len(ticks))
        if (np.diff(tick) > 0).all() and ((task_ns > 0) | ((tick == 0) & (task_ns == 0))).all():
            return task_ns * 1e-9
    by_tick: dict[int, int] = {}
    if isinstance(torques, TorqueTimes):
        pairs = zip(torques.for_tick, torques.task_time_ns, strict=True)
    else:
        pairs = ((m.for_tick, m.task_time_ns) for m in torques or [])
    for tick, task_ns in pairs:
        tick, task_ns = int(tick), int(task_ns)
        if (task_ns > 0 or tick == 0) and tick not in by_tick:
            by_tick[tick] = task_ns
    known = [by_tick.get(tick) for tick in ticks]
    if None not in known and min(known, default=0) >= 0:  # a torque for every state: k · 1e-9, as below
        return np.array(known, dtype=np.int64).reshape(len(ticks)) * 1e-9
    out = np.empty(len(ticks))
    next_known: int | None = None  # the task time of the next state that has a torque
    for i in range(len(ticks) - 1, -1, -1):  # backwards: each missing stretch's cap
        if known[i] is not None:
            next_known = known[i]
        elif next_known is not None:
            known[i] = -1 - next_known  # a cap, marked negative
    last: tuple[int, int] | None = None  # (sim, task) of the last state with a torque
    for i, k in enumerate(known):
        if k is not None and k >= 0:
            last = (sim_ns[i], k)
            out[i] = k * 1e-9
            continue
        run_on = sim_ns[i] if last is None else last[1] + (sim_ns[i] - last[0])
        if k is None and last is not None and echo_ns[i] > 0:
            # after the last torque (the arm down to the run's end): the task stands where the sim says,
            # the newest torque's task time it echoes (what a restarted arm would go on from)
            run_on = min(run_on, int(echo_ns[i]))
        out[i] = (run_on if k is None else min(run_on, -1 - k)) * 1e-9
    return out


def _paused_ticks(states: list[pb.RobotState], torques: list[pb.ArmTorque] | TorqueTimes | None) -> int:
    """How many of the states the arm answered with its task paused (ArmTorque.task_paused)."""
    return _paused_among([int(s.tick) for s in states], torques)


def _paused_among(ticks: list[int], torques: list[pb.ArmTorque] | TorqueTimes | None) -> int:
    """`_paused_ticks` of the states of `ticks`."""
    if isinstance(torques, TorqueTimes):
        if torques.task_paused is None:
            return 0
        paused = {int(t) for t, p in zip(torques.for_tick, torques.task_paused, strict=True) if p}
    else:
        paused = {int(m.for_tick) for m in torques or [] if m.task_paused}
    return sum(tick in paused for tick in ticks) if paused else 0


def _episodes(flags: np.ndarray) -> int:
    """Number of rising edges (separate episodes) in a boolean series."""
    if flags.size == 0:
        return 0
    return int(flags[0]) + int(np.count_nonzero(flags[1:] & ~flags[:-1]))


# The best score of the slice around a desired EE pose depends on the map and the pose alone, not on the
# run: a process that measures several runs of one scenario (a sweep's worker) slices each pose once.
_SLICE_BEST: weakref.WeakKeyDictionary[object, dict[bytes, float]] = weakref.WeakKeyDictionary()


def _best_of_slice(grid: object, T: np.ndarray) -> float:
    """The best score over the IRM-ratio slice (IRM_RATIO_SLICE_M square, IRM_RATIO_RES_M, IRM_RATIO_NYAW
    yaws) around the EE pose T (4, 4), remembered per map object."""
    return _best_of_slices(grid, [T])[0]


def _best_of_slices(grid: object, Ts: list[np.ndarray]) -> list[float]:
    """`_best_of_slice` of each EE pose of Ts (a GridBackend's from its bounds: `_bounded_slice_best`; the
    last slice's best guides the next one's first poses)."""
    try:
        known = _SLICE_BEST.setdefault(grid, {})
    except TypeError:  # not weakly referable: no memory
        known = {}
    keys = [np.asarray(T, dtype=np.float64).tobytes() for T in Ts]
    todo = {key: T for key, T in zip(keys, Ts, strict=True) if key not in known}  # each pose once
    if todo:
        poses = list(todo.values())
        lattices = [
            BaseGrid.around(T[0, 3], T[1, 3], IRM_RATIO_SLICE_M, IRM_RATIO_RES_M, IRM_RATIO_NYAW)
            for T in poses
        ]
        slice_best = _bounded_slice_best if _is_grid_backend(grid) else _whole_slice_best
        bests = [slice_best(grid, T, lattice) for T, lattice in zip(poses, lattices, strict=True)]
        known.update(zip(todo, bests, strict=True))
    return [known[key] for key in keys]


def _whole_slice_best(grid: object, T: np.ndarray, lattice: BaseGrid) -> float:
    return float(grid.slice(T, lattice).max())


def _is_grid_backend(grid: object) -> bool:
    from irm_model.grid import GridBackend  # here: torch's import only where a map is measured

    return isinstance(grid, GridBackend)


# A lookup scores at most the best cell of its (r, z) column (irm_model.grid_map.GridMap.lookup), so the
# slice's best is found by scoring only the poses whose column could beat it.
_COLUMN_BEST: weakref.WeakKeyDictionary[object, np.ndarray] = weakref.WeakKeyDictionary()
# the best of the last slice measured on a map: the next slices' first guess (one scoring pass, mostly)
_LAST_BEST: weakref.WeakKeyDictionary[object, float] = weakref.WeakKeyDictionary()
# [bins] a value within this of a bin's edge counts in both bins: the map bins its own (torch) arithmetic,
# which may differ from this module's in the last bits
_BIN_EDGE_EPS = 1e-9
# the guess stays below the last best by this (less than a float16 score's step): poses of columns whose
# best is the last best exactly are scored first too
_GUESS_BELOW = 1e-6
# without a last best, the first guess is this fraction of the slice's best column
_FIRST_GUESS_FRACTION = 0.95
# the poses scored are padded to a multiple of this (with copies of one of them: a copy changes no
# maximum): no vectorized kernel of the lookup ends on a scalar tail that the whole slice would not
_PAD_POSES = 64


def _row_max_float16(score: np.ndarray) -> np.ndarray:
    """The largest of each row of a float16 array: on the bits as unsigned integers, which order as the
    values do where no sign bit is set (numpy compares float16 in software, many times slower)."""
    bits = np.ascontiguousarray(score, dtype=np.float16).view(np.uint16)
    if bits.size == 0 or bits.max() >= 0x8000:  # a negative value (or -0): by value
        return np.asarray(score, dtype=np.float16).max(axis=1)
    return bits.max(axis=1).view(np.float16)


def _column_best(grid: object) -> np.ndarray:
    """(nr + 2,  nz + 2) float64: the best score of any cell of each (r, z) column of `grid`'s map (its
    float16 scores, as the lookup reads them), 0 for empty columns and on the border outside the lattice."""
    try:
        return _COLUMN_BEST[grid]
    except KeyError:
        pass
    grid_map = grid.map
    spec = grid_map.spec
    best = np.zeros(spec.nr * spec.nz)
    if len(grid_map.cells):
        column = grid_map.cells // spec.n_orientations  # ir · nz + iz (GridMap's rz_occupied); ascending
        row_best = _row_max_float16(grid_map.score).astype(np.float64)
        starts = np.flatnonzero(np.r_[True, column[1:] != column[:-1]])
        best[column[starts]] = np.maximum.reduceat(row_best, starts)
    out = np.zeros((spec.nr + 2, spec.nz + 2))
    out[1:-1, 1:-1] = best.reshape(spec.nr, spec.nz)
    _COLUMN_BEST[grid] = out
    return out


class _SliceBounds:
    """The bound of every pose of a slice (its (r, z) column's best cell): which poses may beat a score."""

    def __init__(self, grid: object, T: np.ndarray, lattice: BaseGrid) -> None:
        spec = grid.map.spec
        self.res = res = spec.position_res_m
        # (r, z) of a base pose: of the map's reference point about joint 1's axis (GridBackend._score_t)
        c_world = T[:3, 3] + T[:3, :3] @ np.asarray(spec.ref_point_ee_m, dtype=np.float64)
        T_ba = grid.robot.T_base_armbase
        t_ba = T_ba[:3, 3] + (T_ba[:3, :3] @ spec.axis_point() if spec.has_axis_offset else 0.0)
        fz = (c_world[2] - t_ba[2] - spec.z_min_m) / res  # one z for the whole slice
        iz = np.clip(np.floor([fz - _BIN_EDGE_EPS, fz + _BIN_EDGE_EPS]), -1, spec.nz).astype(np.intp) + 1
        bounds = _column_best(grid)
        self.bound_of_r = np.maximum(bounds[:, iz[0]], bounds[:, iz[1]])  # (nr + 2,), border at the ends
        cos_yaw, sin_yaw = np.cos(lattice.yaw), np.sin(lattice.yaw)
        dx = c_world[0] - (lattice.x[:, None] + (cos_yaw * t_ba[0] - sin_yaw * t_ba[1]))  # (nx, nyaw)
        dy = c_world[1] - (lattice.y[:, None] + (sin_yaw * t_ba[0] + cos_yaw * t_ba[1]))  # (ny, nyaw)
        # (poses,) [m²] in C order (lattice.poses()'s)
        self.r2 = ((dx * dx)[:, None, :] + (dy * dy)[None, :, :]).ravel()

    def above(self, score: float) -> np.ndarray:
        """A mask of the poses whose r may fall in a column whose best beats `score`."""
        ok = np.r_[False, self.bound_of_r[1:-1] > score, False]
        mask = np.zeros(len(self.r2), dtype=bool)
        edges = np.flatnonzero(ok[1:] != ok[:-1])  # runs of such columns: table rows [start + 1, stop]
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            b0, b1 = start, stop - 1  # the run's first and last bins (table row - 1)
            lo2 = -1.0 if b0 == 0 else ((b0 - _BIN_EDGE_EPS) * self.res) ** 2
            hi2 = ((b1 + 1 + _BIN_EDGE_EPS) * self.res) ** 2
            mask |= (self.r2 >= lo2) & (self.r2 <= hi2)
        return mask


def _bounded_slice_best(grid: object, T: np.ndarray, lattice: BaseGrid) -> float:
    """`float(grid.slice(T, lattice).max())` of a GridBackend, to the bit, from the scores of a few poses:
    those whose (r, z) column's best cell (`_SliceBounds`) beats a guess (the last slice's best), then, if
    their best falls below the guess, those whose column beats that best. A pose's score is the map's own
    (`score_grouped`: `slice`'s arithmetic pose by pose); the bounds only choose which poses to score."""
    T = np.asarray(T, dtype=np.float64)
    bounds = _SliceBounds(grid, T, lattice)
    last = _LAST_BEST.get(grid)
    guess = _FIRST_GUESS_FRACTION * bounds.bound_of_r.max() if last is None else last - _GUESS_BELOW
    first = bounds.above(guess)
    best = _score_poses(grid, T, lattice, np.flatnonzero(first))
    if best < guess:  # poses whose column beats the best found may lie outside the first ones
        best = max(best, _score_poses(grid, T, lattice, np.flatnonzero(bounds.above(best) & ~first)))
    try:
        _LAST_BEST[grid] = best
    except TypeError:  # not weakly referable: no guess kept
        pass
    return best


def _score_poses(grid: object, T: np.ndarray, lattice: BaseGrid, flat: np.ndarray) -> float:
    """The best score of the lattice poses of C-order indices `flat` for the EE pose T (0 for none)."""
    if len(flat) == 0:
        return 0.0
    flat = np.concatenate((flat, np.full(-len(flat) % _PAD_POSES, flat[0])))
    i, j, k = np.unravel_index(flat, (lattice.nx, lattice.ny, lattice.nyaw))
    bases = np.stack((lattice.x[i], lattice.y[j], lattice.yaw[k]), axis=1)
    return float(grid.score_grouped(T[None], bases[None]).max())


# A GridBackend scores this many (EE pose, base pose) pairs in one call: fewer than one vectorized step of
# torch's element-wise loops (two vectors: 16 doubles with AVX-512, 8 with AVX2, 4 with NEON), so every
# pair takes the scalar path of its atan2 and hypot, as a pair scored alone does: the same bits as one
# call per pair
_PAIRS_PER_CALL = 3


def _scores_at(grid: object, Ts: list[np.ndarray], bases: list[tuple[float, float, float]]) -> list[float]:
    """`grid.score` of each (EE pose (4, 4), base pose (x, y, yaw)) pair: a GridBackend's _PAIRS_PER_CALL at
    a time, another backend's one by one."""
    if not _is_grid_backend(grid):
        return [float(grid.score(T[None], np.array([b]))[0]) for T, b in zip(Ts, bases, strict=True)]
    out: list[float] = []
    for at in range(0, len(Ts), _PAIRS_PER_CALL):
        chunk = slice(at, at + _PAIRS_PER_CALL)
        out += grid.score(np.stack(Ts[chunk]), np.array(bases[chunk], dtype=np.float64)).tolist()
    return out


def irm_score_ratio(
    grid: object, scenario: Scenario, states: list[pb.RobotState], t_from_s: float = 0.0
) -> tuple[float, float, int]:
    """(mean, min, samples) over states every IRM_RATIO_EVERY_S of t ≥ t_from_s of the IRM score at the
    actual base pose over the best score of the slice (IRM_RATIO_SLICE_M square around the desired EE
    pose, IRM_RATIO_RES_M, IRM_RATIO_NYAW yaws): how close to the best reachable base the base stayed.

    `grid` is an irm_model.grid.GridBackend (the exact map: the reference, whatever planned the run).
    Samples where no base pose of the slice reaches the EE are left out.
    """
    sim_ns = [s.header.sim_time_ns for s in states]
    return _irm_ratio(grid, scenario, sim_ns, lambda i: true_base_pose(states[i]), t_from_s)


def _irm_ratio(
    grid: object,
    scenario: Scenario,
    sim_ns: list[int],
    true_base_of: Callable[[int], tuple[float, float, float]],
    t_from_s: float = 0.0,
) -> tuple[float, float, int]:
    """`irm_score_ratio` of states given as their sim times [ns] and the true base pose of state i."""
    samples: list[tuple[int, np.ndarray]] = []  # (state, desired EE pose)
    next_t_s = t_from_s
    for i, t_ns in enumerate(sim_ns):
        t_s = t_ns * 1e-9
        if t_s + 1e-9 < next_t_s:
            continue
        next_t_s = t_s + IRM_RATIO_EVERY_S
        samples.append((i, scenario.trajectory.sample_world_T(t_s)))
    bests = _best_of_slices(grid, [T for _, T in samples])
    reached = [(i, T, best) for (i, T), best in zip(samples, bests, strict=True) if best > 0.0]
    scores = _scores_at(grid, [T for _, T, _ in reached], [true_base_of(i) for i, _, _ in reached])
    ratios = [score / best for score, (_, _, best) in zip(scores, reached, strict=True)]
    if not ratios:
        raise ValueError(f"no state at t >= {t_from_s:.2f} s with a reachable EE pose: no IRM ratio")
    return float(np.mean(ratios)), float(np.min(ratios)), len(ratios)


# states per batch of ArmKinematics.jacobians: its work arrays (batch, joints, 4, 4) stay in the cache
# (~1 MB); batches of 4096 took twice the CPU. Any batch gives the same values (the same products per state)
JACOBIAN_BATCH = 1024


def _singular_values(kin: ArmKinematics, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The singular values (states, min(6, joints)) of the Jacobian at each configuration (a row of Q
    (states, joints)), and which states have them (states,) bool: not where LAPACK fails or gives a
    non-finite value (their row is NaN). One batched call (LAPACK once per matrix, as matrix by matrix:
    the same values to the bit); matrix by matrix only when the batch fails."""
    k = min(6, kin.n_joints)
    if len(Q) == 0:
        return np.empty((0, k)), np.empty(0, dtype=bool)
    J = kin.jacobians(Q, chunk=JACOBIAN_BATCH)  # (states, 6, joints), kin.jacobian's values stacked
    try:
        svs = np.ascontiguousarray(np.linalg.svd(J, compute_uv=False))  # (states, k)
    except np.linalg.LinAlgError:
        svs = np.full((len(J), k), np.nan)
        for i, Ji in enumerate(J):
            try:
                svs[i] = np.linalg.svd(Ji, compute_uv=False)
            except np.linalg.LinAlgError:
                pass
    return svs, np.isfinite(svs).all(axis=1)


def _dot_rows(v: np.ndarray) -> np.ndarray:
    """v_i · v_i of each row of v (n, 3), as `v_i.dot(v_i)` computes it: the same BLAS dot per row (a
    (1, 3) @ (3, 1) product of a stack), not a sum whose order (or fused multiply-add) could differ."""
    v = np.ascontiguousarray(v)  # the layout numpy hands BLAS as it does a single vector's
    return (v[:, None, :] @ v[:, :, None])[:, 0, 0]


def _lspb_poses(table: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """The poses (n, 7: x, y, z m, qw, qx, qy, qz) of an LSPB of a constant orientation at the times t_s
    (n,) [s], from its `compiled_table`: sim.trajectory's _Lspb and _smooth_ramp, blend by blend, over all
    times at once with the scalar code's operations (each blend's ramp, then p += Δv · R), to the bit."""
    tb, n_blends = float(table[0]), int(table[1])
    h = 0.5 * tb
    t_s = np.asarray(t_s, dtype=np.float64)
    p = np.empty((len(t_s), 3))
    p[:] = table[2:5]
    going = np.ones(len(t_s), dtype=bool)  # no blend met yet that has not started (the scalar loop's break)
    for k in range(n_blends):
        centre, dv = table[9 + 4 * k], table[10 + 4 * k : 13 + 4 * k]
        tau = t_s - centre
        u = tau + h
        before, after = tau <= -h, tau >= h
        r = np.where(before, 0.0, np.where(after, tau, u * u / (2.0 * tb)))
        dr = np.where(before, 0.0, np.where(after, 1.0, u / tb))
        going &= (r != 0.0) | (dr != 0.0)
        if not going.any():
            break
        p = np.where(going[:, None], p + dv * r[:, None], p)
    out = np.empty((len(t_s), 7))
    out[:, :3] = p
    out[:, 3:] = table[5:9]
    return out


def _reference_poses(trajectory: object, t_s: np.ndarray) -> np.ndarray:
    """The trajectory's poses (n, 7: x, y, z m, qw, qx, qy, qz) at the times t_s (n,) [s], as
    `sample_lists` gives them: an LSPB of a constant orientation all at once (`_lspb_poses`), another
    time by time."""
    table = trajectory.compiled_table() if hasattr(trajectory, "compiled_table") else None
    if table is not None:
        return _lspb_poses(table, t_s)
    sample = trajectory.sample_lists
    ref = np.array([(*pos, *quat) for pos, quat, *_ in map(sample, t_s.tolist())], dtype=np.float64)
    return ref.reshape(len(t_s), 7)


def _ee_errors(scenario: Scenario, t_task_s: np.ndarray, ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position error [m], rotation error [rad]) (n,) of the true EE poses `ee` (n, 7: x, y, z m, qw,
    qx, qy, qz) against the trajectory at the task times: |ref − p| and |sim.trajectory.rotation_error(
    q_ref, q)|, over all states at once with the scalar code's operations, to the bit."""
    ref = _reference_poses(scenario.trajectory, t_task_s)
    d = ref[:, :3] - ee[:, :3]
    pos_err = np.sqrt(_dot_rows(d))
    # q_e = q_ref ⊗ conj(q) (sim.trajectory.quat_mul, term by term in its order), in w >= 0
    aw, ax, ay, az = ref[:, 3], ref[:, 4], ref[:, 5], ref[:, 6]
    bw, bx, by, bz = ee[:, 3], -ee[:, 4], -ee[:, 5], -ee[:, 6]
    qe = np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=1,
    )
    qe[qe[:, 0] < 0] *= -1.0
    # e = 2 log(q_e) (sim.trajectory.quat_log): math.atan2 per state, as libm gives it (numpy's own may
    # round otherwise)
    v = qe[:, 1:]
    s = np.sqrt(_dot_rows(v))
    small = s < 1e-12
    s_safe = np.where(small, 1.0, s)
    k = np.array(list(map(math.atan2, s_safe.tolist(), qe[:, 0].tolist())), dtype=np.float64) / s_safe
    log = np.where(small[:, None], v, k[:, None] * v)
    e = 2.0 * log
    rot_err = np.sqrt(_dot_rows(e))
    return pos_err, rot_err


def compute_figures(
    scenario: Scenario,
    robot: Robot,
    states: list[pb.RobotState] | StateColumns,
    plans: list[pb.MpcPlan] | None = None,
    *,
    planner: str,
    seed: int,
    expected_ticks: int | None = None,
    series_every: int = 20,
    irm_grid: object | None = None,
    skipped: dict[str, int] | None = None,
    torques: list[pb.ArmTorque] | TorqueTimes | None = None,
) -> tuple[RunFigures, TimeSeries]:
    """Figures and decimated time series of a run from its recorded states (RobotState messages, or the
    columns of them an in-process run records: the same figures) and MPC plans; with
        `irm_grid` (a GridBackend) also the IRM ratio over the whole run (`irm_score_ratio`). With the arm's
    `torques`, the EE error is against the reference at the task's time (`task_times_s`).

        Bad samples never stop it: states `clean_states` leaves out, states whose Jacobian has no SVD and
        plans with a non-finite solve time are skipped and counted in `skipped_samples` (by reason, added
        to `skipped`, e.g. the recording's undecodable samples); with no usable state at all the figures
        say so (`no_figures`)."""
    skipped_samples = dict(skipped or {})

    def skip(reason: str, n: int = 1) -> None:
        if n:
            skipped_samples[reason] = skipped_samples.get(reason, 0) + n

    max_tick = None if expected_ticks is None else expected_ticks  # ticks 0..N of an N-tick run
    nj = robot.n_joints
    messages: list[pb.RobotState] | None = None
    if isinstance(states, StateColumns):
        if states.truth.shape[1] != nj + 10:
            raise ValueError(
                f"the state columns' truth has {states.truth.shape[1]} values a state, the {robot.name} "
                f"needs {nj} joints + 10 (base and EE pose)"
            )
        columns, dropped = _clean_columns(states, max_tick)
    else:
        messages, columns, dropped = _clean_messages(list(states), nj, max_tick)
    for reason, n in dropped.items():
        skip(f"state_{reason}", n)
    kin = ArmKinematics(robot)
    truth = columns.truth
    svs, has_svd = _singular_values(kin, np.ascontiguousarray(truth[:, :nj]))  # (states, joints), as built
    n_svd = int(np.count_nonzero(has_svd))
    skip("state_no_svd", len(columns) - n_svd)
    if n_svd < len(columns):
        keep = np.flatnonzero(has_svd)
        columns = columns.rows(keep)
        truth = columns.truth
        svs = svs[keep]
        if messages and n_svd:  # the fidelity of the first state kept
            columns = replace(columns, fidelity=messages[keep[0]].fidelity)
    if not len(columns):
        return no_figures(
            scenario.name,
            planner,
            seed,
            "the recording holds no usable sim/state message: the run did not start"
            + (f" (skipped: {skipped_samples})" if skipped_samples else ""),
            skipped_samples,
        ), TimeSeries()
    Q = np.ascontiguousarray(truth[:, :nj])  # (states, joints)
    good_plans = [p for p in plans or [] if math.isfinite(p.solve_ms)]
    skip("plan_non_finite", len(plans or []) - len(good_plans))
    plans = good_plans
    n = len(columns)
    ticks, sim_ns = columns.tick.tolist(), columns.sim_time_ns.tolist()
    t_s = columns.sim_time_ns * 1e-9  # int64 [ns]
    # the reference each state is measured against: the trajectory at the task's time (paused while a
    # service the task needs was down); without torques (or pauses) that is the sim time
    t_task_s = _task_times_s(ticks, sim_ns, columns.task_time_ns, torques) if torques else t_s
    pos_err, rot_err = _ee_errors(scenario, t_task_s, truth[:, nj + 3 :])
    lower, upper = robot.q_lower, robot.q_upper
    margin = NEAR_LIMIT_FRACTION * (upper - lower)
    manip = np.prod(svs, axis=1)  # = sqrt(det(J Jᵀ)); row by row as np.prod(sv) (C order, as one row)
    sigma_min = svs[:, -1].copy()
    near = np.any((Q - lower < margin) | (upper - Q < margin), axis=1)
    base_xy = truth[:, nj : nj + 2]  # (n, 2)
    contacts = columns.contacts > 0
    solve_stats = median_p99([p.solve_ms for p in plans or []])
    fallbacks: dict[str, int] = {}
    backends: dict[str, int] = {}
    for p in plans or []:
        fallbacks[p.fallback or "none"] = fallbacks.get(p.fallback or "none", 0) + 1
        if p.irm_backend:
            backends[p.irm_backend] = backends.get(p.irm_backend, 0) + 1
    completed = expected_ticks is None or n >= expected_ticks
    collisions = _episodes(contacts)
    ee_rms = float(np.sqrt(np.mean(pos_err**2)))
    figures = RunFigures(
        scenario=scenario.name,
        planner=planner,
        seed=seed,
        ticks=n,
        sim_time_s=float(t_s[-1]),
        completed=completed,
        ee_pos_rms_m=ee_rms,
        ee_pos_max_m=float(pos_err.max()),
        ee_rot_rms_rad=float(np.sqrt(np.mean(rot_err**2))),
        ee_rot_max_rad=float(rot_err.max()),
        manip_mean=float(manip.mean()),
        manip_min=float(manip.min()),
        sigma_min_mean=float(sigma_min.mean()),
        sigma_min_min=float(sigma_min.min()),
        near_limit_fraction=float(near.mean()),
        base_path_m=float(np.sum(np.linalg.norm(np.diff(base_xy, axis=0), axis=1))),
        collisions=collisions,
        contact_ticks=int(contacts.sum()),
        arm_hold_ticks=int(np.count_nonzero(columns.arm_holding)),
        base_hold_ticks=int(np.count_nonzero(columns.base_holding)),
        solve_ms_median=solve_stats.get("median", 0.0),
        solve_ms_p99=solve_stats.get("p99", 0.0),
        plan_fallbacks=fallbacks,
        irm_backends=backends,
        success=bool(completed and collisions == 0 and ee_rms < SUCCESS_EE_RMS_M),
        skipped_samples=skipped_samples,
        fidelity=columns.fidelity or "ideal",
        task_paused_ticks=_paused_among(ticks, torques),
    )
    if irm_grid is not None:
        try:
            figures.irm_ratio_mean, figures.irm_ratio_min, _ = _irm_ratio(
                irm_grid, scenario, sim_ns, lambda i: tuple(truth[i, nj : nj + 3].tolist())
            )
        except ValueError:  # no reachable EE pose in the run: no ratio (None), the rest stands
            pass
    k = slice(None, None, max(1, series_every))
    series = TimeSeries(
        t_s=t_s[k].tolist(),
        ee_pos_err_m=pos_err[k].tolist(),
        manipulability=manip[k].tolist(),
        base_x_m=base_xy[k, 0].tolist(),
        base_y_m=base_xy[k, 1].tolist(),
    )
    return figures, series
