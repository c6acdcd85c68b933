"""Metrics of one run, computed from its recording (the bytes the bus carried), not from any service's claims.

EE errors are against the scenario's trajectory at each state's sim time; manipulability and the smallest
singular value of J come from the recorded joint angles through `ArmKinematics`; collisions are the
contact episodes the sim reported (`RobotState.contacts`), so a planner can not hide them.
"""

from __future__ import annotations

import math
import weakref
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from irm_model.backend import BaseGrid
from schemas import irmpc_pb2 as pb
from services.sim.core import true_base_pose, true_ee_pose, true_fields
from services.stats import median_p99
from sim.kinematics import ArmKinematics
from sim.robot import Robot
from sim.scenario import Scenario
from sim.trajectory import rotation_error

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


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))  # map: no generator frame per value (every state's 17)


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
    skipped: dict[str, int] = {}

    def skip(reason: str) -> None:
        skipped[reason] = skipped.get(reason, 0) + 1

    whole: list[pb.RobotState] = []
    for s in states:
        # what the figures use: the sim's truth (services/sim/core.true_*; the measured fields without it)
        q, base, p = true_fields(s)
        if len(q) != n_joints:
            skip("q_length")
        elif not _finite(*q, *base, p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz):
            skip("non_finite")
        else:
            whole.append(s)
    # the run's tick length: what most states say (a stray state can not change it)
    lengths = Counter(s.header.sim_time_ns // s.tick for s in whole if s.tick > 0)
    dt_ns = lengths.most_common(1)[0][0] if lengths else None
    kept: list[pb.RobotState] = []
    for s in whole:
        if dt_ns is not None and s.header.sim_time_ns != s.tick * dt_ns:
            skip("inconsistent_time")
        elif max_tick is not None and s.tick > max_tick:
            skip("tick_out_of_range")
        else:
            kept.append(s)
    kept.sort(key=lambda s: s.tick)  # stable: of two with one tick, the first recorded comes first
    out: list[pb.RobotState] = []
    for s in kept:
        if out and out[-1].tick == s.tick:
            skip("duplicate_tick")
        else:
            out.append(s)
    return out, skipped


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


def task_times_s(states: list[pb.RobotState], torques: list[pb.ArmTorque] | None) -> np.ndarray:
    """The task time [s] of each state: the `task_time_ns` of the arm's torque for its tick (the
    reference the arm tracked then: sim time less every pause, services/arm/core.TaskClock). A tick
    without a torque (the arm was down, or its states did not reach it) lies between two that have one,
    a and b: its task time runs on from a's with sim time but never past b's (when the task stood still
    in between, it stands still there too); after the last torque it runs on with sim time, but never past
    the states' own `task_time_ns` (the sim's echo of the newest torque's: an arm down to the run's end
    paused the task); before the first: sim time. Torques without the field (recordings from before it)
    count as none."""
    by_tick: dict[int, int] = {}
    for m in torques or []:
        tick, task_ns = int(m.for_tick), int(m.task_time_ns)
        if (task_ns > 0 or tick == 0) and tick not in by_tick:
            by_tick[tick] = task_ns
    sim_ns = [int(s.header.sim_time_ns) for s in states]
    known = [by_tick.get(int(s.tick)) for s in states]
    out = np.empty(len(states))
    next_known: int | None = None  # the task time of the next state that has a torque
    for i in range(len(states) - 1, -1, -1):  # backwards: each missing stretch's cap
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
        if k is None and last is not None and states[i].task_time_ns > 0:
            # after the last torque (the arm down to the run's end): the task stands where the sim says,
            # the newest torque's task time it echoes (what a restarted arm would go on from)
            run_on = min(run_on, int(states[i].task_time_ns))
        out[i] = (run_on if k is None else min(run_on, -1 - k)) * 1e-9
    return out


def _paused_ticks(states: list[pb.RobotState], torques: list[pb.ArmTorque] | None) -> int:
    """How many of the states the arm answered with its task paused (ArmTorque.task_paused)."""
    paused = {int(m.for_tick) for m in torques or [] if m.task_paused}
    return sum(int(s.tick) in paused for s in states)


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
    try:
        known = _SLICE_BEST.setdefault(grid, {})
    except TypeError:  # not weakly referable: no memory
        known = {}
    key = np.asarray(T, dtype=np.float64).tobytes()
    if key not in known:
        lattice = BaseGrid.around(T[0, 3], T[1, 3], IRM_RATIO_SLICE_M, IRM_RATIO_RES_M, IRM_RATIO_NYAW)
        known[key] = float(grid.slice(T, lattice).max())
    return known[key]


def irm_score_ratio(
    grid: object, scenario: Scenario, states: list[pb.RobotState], t_from_s: float = 0.0
) -> tuple[float, float, int]:
    """(mean, min, samples) over states every IRM_RATIO_EVERY_S of t ≥ t_from_s of the IRM score at the
    actual base pose over the best score of the slice (IRM_RATIO_SLICE_M square around the desired EE
    pose, IRM_RATIO_RES_M, IRM_RATIO_NYAW yaws): how close to the best reachable base the base stayed.

    `grid` is an irm_model.grid.GridBackend (the exact map: the reference, whatever planned the run).
    Samples where no base pose of the slice reaches the EE are left out.
    """
    ratios = []
    next_t_s = t_from_s
    for m in states:
        t_s = m.header.sim_time_ns * 1e-9
        if t_s + 1e-9 < next_t_s:
            continue
        next_t_s = t_s + IRM_RATIO_EVERY_S
        T = scenario.trajectory.sample_world_T(t_s)
        best = _best_of_slice(grid, T)
        if best <= 0.0:
            continue
        score = float(grid.score(T[None], np.array([true_base_pose(m)]))[0])
        ratios.append(score / best)
    if not ratios:
        raise ValueError(f"no state at t >= {t_from_s:.2f} s with a reachable EE pose: no IRM ratio")
    return float(np.mean(ratios)), float(np.min(ratios)), len(ratios)


def _singular_values(kin: ArmKinematics, Q: np.ndarray) -> list[np.ndarray | None]:
    """The singular values (6,) of the Jacobian at each configuration (a row of Q (states, joints)), None
    where it has no SVD (LAPACK fails, or gives a non-finite value). One batched call (LAPACK once per
    matrix, as matrix by matrix: the same values to the bit); matrix by matrix only when the batch fails."""
    if len(Q) == 0:
        return []
    J = kin.jacobians(Q)  # (states, 6, joints), kin.jacobian's values stacked
    try:
        svs = np.linalg.svd(J, compute_uv=False)  # (states, 6)
        finite = np.isfinite(svs).all(axis=1)  # one test for all, not one per state
        return [sv if ok else None for sv, ok in zip(svs, finite.tolist(), strict=True)]
    except np.linalg.LinAlgError:
        pass
    out: list[np.ndarray | None] = []
    for Ji in J:
        try:
            sv = np.linalg.svd(Ji, compute_uv=False)
        except np.linalg.LinAlgError:
            sv = None
        out.append(sv if sv is not None and np.all(np.isfinite(sv)) else None)
    return out


def compute_figures(
    scenario: Scenario,
    robot: Robot,
    states: list[pb.RobotState],
    plans: list[pb.MpcPlan] | None = None,
    *,
    planner: str,
    seed: int,
    expected_ticks: int | None = None,
    series_every: int = 20,
    irm_grid: object | None = None,
    skipped: dict[str, int] | None = None,
    torques: list[pb.ArmTorque] | None = None,
) -> tuple[RunFigures, TimeSeries]:
    """Figures and decimated time series of a run from its recorded states (and MPC plans); with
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
    states, dropped = clean_states(list(states), robot.n_joints, max_tick)
    for reason, n in dropped.items():
        skip(f"state_{reason}", n)
    kin = ArmKinematics(robot)
    # (states, joints): one array from the plain lists (clean_states kept n_joints per state)
    Q = np.array([true_fields(s)[0] for s in states], dtype=np.float64).reshape(len(states), robot.n_joints)
    svs = _singular_values(kin, Q)
    keep = [i for i, sv in enumerate(svs) if sv is not None]
    skip("state_no_svd", len(states) - len(keep))
    if len(keep) < len(states):
        states, Q = [states[i] for i in keep], Q[keep]
    if not states:
        return no_figures(
            scenario.name,
            planner,
            seed,
            "the recording holds no usable sim/state message: the run did not start"
            + (f" (skipped: {skipped_samples})" if skipped_samples else ""),
            skipped_samples,
        ), TimeSeries()
    good_plans = [p for p in plans or [] if math.isfinite(p.solve_ms)]
    skip("plan_non_finite", len(plans or []) - len(good_plans))
    plans = good_plans
    n = len(states)
    t_s = np.array([s.header.sim_time_ns for s in states], dtype=np.int64) * 1e-9
    # the reference each state is measured against: the trajectory at the task's time (paused while a
    # service the task needs was down); without torques (or pauses) that is the sim time
    t_task_s = task_times_s(states, torques) if torques else t_s
    pos_err = np.empty(n)
    rot_err = np.empty(n)
    lower, upper = robot.q_lower, robot.q_upper
    margin = NEAR_LIMIT_FRACTION * (upper - lower)
    sample = scenario.trajectory.sample_lists
    for i, s in enumerate(states):
        ref_pos, ref_quat = sample(t_task_s[i])[:2]
        T = true_ee_pose(s)  # the truth, whatever the controllers measured
        # |d| as np.linalg.norm computes it for a vector (sqrt(d · d)), without its Python checks
        d = np.array([ref_pos[0] - T.x, ref_pos[1] - T.y, ref_pos[2] - T.z])
        pos_err[i] = math.sqrt(d.dot(d))
        e = rotation_error(np.array(ref_quat), np.array([T.qw, T.qx, T.qy, T.qz]))
        rot_err[i] = math.sqrt(e.dot(e))
    SV = np.array([svs[i] for i in keep])  # (states, 6)
    manip = np.prod(SV, axis=1)  # = sqrt(det(J Jᵀ)); row by row as np.prod(sv)
    sigma_min = SV[:, -1].copy()
    near = np.any((Q - lower < margin) | (upper - Q < margin), axis=1)
    base_xy = np.array([true_base_pose(s)[:2] for s in states], dtype=np.float64)  # (n, 2)
    contacts = np.array([s.contacts > 0 for s in states])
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
        arm_hold_ticks=int(sum(s.arm_holding for s in states)),
        base_hold_ticks=int(sum(s.base_holding for s in states)),
        solve_ms_median=solve_stats.get("median", 0.0),
        solve_ms_p99=solve_stats.get("p99", 0.0),
        plan_fallbacks=fallbacks,
        irm_backends=backends,
        success=bool(completed and collisions == 0 and ee_rms < SUCCESS_EE_RMS_M),
        skipped_samples=skipped_samples,
        fidelity=states[0].fidelity or "ideal",
        task_paused_ticks=_paused_ticks(states, torques),
    )
    if irm_grid is not None:
        try:
            figures.irm_ratio_mean, figures.irm_ratio_min, _ = irm_score_ratio(irm_grid, scenario, states)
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
