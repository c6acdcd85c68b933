"""The MPC service over real Zenoh, every service its own process (peer, loopback, multicast off), lockstep:

* sim (`--base-source mpc`) + arm + irm (grid backend) + mpc + recorder on the linear path: the EE tracks
  within a millimetre, the base stays where the IRM scores well, nothing touches anything, and every MPC
  tick has its plan with a status and the fallback it used;
* without the irm service the MPC's in-process grid answers, and every plan names it;
* bad input (NaN horizons and a stale state, rejected by the shell; wrong-robot IRM answers, from a
  scripted participant) is
  refused, the base is braked to a stop, and the MPC answers every tick and stays alive.

A small voxel map is built once for the module (seeded, 3e5 samples, 5 cm, π/4, 32 azimuth bins); the
irm service, the MPC's fallback and the checks of the IRM score all use it.
"""

from __future__ import annotations

import json
import threading
from collections import Counter
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas import irmpc_pb2 as pb
from services.arm.closed_loop import tracking_error
from services.bus import Publisher, declare_alive, open_session, serve
from services.planning.horizon import horizon_from_msg, matrix_to_pose, pose_to_matrix
from services.planning.irm_guide import AnalyticIrm, BackendIrm
from sim.physics import SimState
from sim.robot import load_robot
from sim.scenario import load_scenario
from tests.procs import Proc, start
from tests.services.loop_procs import PeerBus, peer_bus, recorded, states

SVC = "services.registry"
PERIOD = 50  # MPC ticks: every 50 physics ticks (20 Hz)
ROBOT = load_robot()
SCENARIO_T = load_scenario("linear").trajectory.sample_world_T  # t [s] -> T_world_ee (4, 4)
# the arm's EE horizon as long as the MPC's (N = 20 steps of 0.1 s: 21 poses)
ARM_HORIZON = ("--horizon-steps", "21", "--horizon-dt-s", "0.1")
# generous wall-clock budgets so that a loaded machine changes no result (lockstep: sim time is unaffected)
SLACK = ("--tick-timeout-ms", "5000")
MPC_SLACK = ("--irm-timeout-ms", "1000", "--irm-first-timeout-ms", "5000")


@pytest.fixture(scope="module")
def grid_map(small_map_path: Path) -> Path:
    """The session's small map (tests/conftest.py): 300k samples, seed 0, 45-degree cells, 32 azimuth bins."""
    return small_map_path


def _sim_state(m: pb.RobotState) -> SimState:
    T = m.T_world_ee
    return SimState(
        m.tick, m.header.sim_time_ns, np.array([m.base_x, m.base_y, m.base_yaw]), np.zeros(3), m.base_v,
        m.base_omega, np.array(m.q), np.array(m.qd), np.array(m.tau), np.array([T.x, T.y, T.z]),
        np.array([T.qw, T.qx, T.qy, T.qz]), m.arm_holding, m.base_holding, m.rejected_commands,
    )  # fmt: skip


def _ee_errors(scenario, msgs: list[pb.RobotState]) -> tuple[float, float]:
    err = np.array([tracking_error(scenario, _sim_state(m))[0] for m in msgs])
    return float(np.sqrt(np.mean(err**2))), float(err.max())


def _sim(bus: PeerBus, duration_s: float, wait_for: str) -> list[str]:
    return [
        SVC, "sim", *bus.listen_args(), "--scenario", "linear", "--base-source", "mpc",
        "--mpc-period-ticks", str(PERIOD), "--duration-s", str(duration_s), "--wait-for", wait_for, *SLACK,
    ]  # fmt: skip


def _mpc(bus: PeerBus, *args: str) -> list[str]:
    return [SVC, "mpc", *bus.connect_args(), "--scenario", "linear", "--mpc-period-ticks", str(PERIOD), *args]


def _arm(bus: PeerBus) -> list[str]:
    return [
        SVC,
        "arm",
        *bus.connect_args(),
        "--scenario",
        "linear",
        "--mpc-period-ticks",
        str(PERIOD),
        *ARM_HORIZON,
    ]


def _finish(sim: Proc, others: list[Proc], rec: Proc) -> dict:
    """Wait for the sim, stop the others (SIGINT: each prints its summary), then the recorder."""
    assert sim.wait(240) == 0, sim.output()
    for p in others:
        assert p.stop() == 0, p.output()
    assert rec.stop() == 0
    return sim.json_out()


def _last_status(path: Path, bus: PeerBus, service: str) -> pb.ServiceStatus:
    found = recorded(path, bus.key(f"{service}/status"), pb.ServiceStatus)
    assert found, f"no {service}/status recorded"
    return found[-1]


# ---------------------------------------------------------------------------------------------- pure parts


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_poses_round_trip_through_the_message(seed):
    rng = np.random.default_rng(seed)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        T = pose_to_matrix(pb.Pose(x=1.0, y=-2.0, z=0.5, qw=q[0], qx=q[1], qy=q[2], qz=q[3]))
        np.testing.assert_allclose(pose_to_matrix(matrix_to_pose(T, pb.Pose())), T, atol=1e-12)
    assert np.isnan(pose_to_matrix(pb.Pose(x=1.0))[:3, :3]).all()  # a zero quaternion: refused downstream


def test_a_short_horizon_is_extended_at_its_last_velocity():
    msg = pb.EeHorizon()
    msg.header.sim_time_ns = 0
    for k in range(3):
        matrix_to_pose(SCENARIO_T(0.1 * k), msg.T_world_ee.add())
        msg.sim_time_ns.append(k * 100_000_000)
        msg.twist.extend([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    ee = horizon_from_msg(msg).extended(1_000_000_000, 100_000_000)
    assert ee.problem() is None and len(ee.sim_time_ns) == 11 and ee.sim_time_ns[-1] == 1_000_000_000
    np.testing.assert_allclose(ee.T_world_ee[-1, 0, 3] - ee.T_world_ee[2, 0, 3], 0.1 * 0.8)
    np.testing.assert_array_equal(ee.T_world_ee[-1, :3, :3], ee.T_world_ee[2, :3, :3])


def _answer_for(q: pb.IrmQuery, **fields: object) -> pb.IrmAnswer:
    K = len(q.base_x)
    a = pb.IrmAnswer(backend="grid", robot_hash=ROBOT.model_hash, status="ok", query_seq=q.header.seq)
    a.score.extend([0.5] * K)
    for name in ("grad_x", "grad_y", "grad_yaw", "centroid_x", "centroid_y", "centroid_yaw"):
        getattr(a, name).extend([0.0] * K)
    for name, value in fields.items():
        if isinstance(value, list):
            del getattr(a, name)[:]
            getattr(a, name).extend(value)
        else:
            setattr(a, name, value)
    return a


def test_irm_answers_become_guides_or_are_refused_by_name():
    from services.mpc.service import build_query, guide_from_answer

    K = 4
    times = np.arange(K, dtype=np.int64) * 100_000_000
    T = np.stack([SCENARIO_T(t * 1e-9) for t in times])
    base = np.zeros((K, 3))
    q = build_query(7, ROBOT.model_hash, 0, times, T, base, 0.3)
    assert len(q.T_world_ee) == K and q.header.seq == 7 and q.robot_hash == ROBOT.model_hash
    guide, why = guide_from_answer(_answer_for(q), q, base, 0, 100_000_000)
    assert why == "" and guide.problem(K) is None and guide.backend == "grid"
    assert guide_from_answer(_answer_for(q, status="error", fallback_reason="bad query"), q, base, 0, 1)[
        1
    ] == ("irm_error:bad query")
    assert guide_from_answer(_answer_for(q, query_seq=6), q, base, 0, 1)[1].startswith(
        "irm_refused:query_seq"
    )
    assert guide_from_answer(_answer_for(q, score=[0.5] * (K - 1)), q, base, 0, 1)[1].startswith(
        "irm_refused:shape"
    )
    # values the core refuses itself, naming them: another robot's map, NaN
    wrong, _ = guide_from_answer(_answer_for(q, robot_hash="0123456789abcdef"), q, base, 0, 1)
    assert wrong.robot_hash == "0123456789abcdef"
    nan, _ = guide_from_answer(_answer_for(q, score=[float("nan")] * K), q, base, 0, 1)
    assert nan.problem(K).startswith("nan")


@pytest.mark.slow
def test_closed_loop_with_the_irm_service_tracks_and_keeps_the_base_where_the_irm_is_good(tmp_path, grid_map):
    sc = load_scenario("linear")
    duration_s = 8.0
    bus, out = peer_bus(), tmp_path / "mpc.mcap"
    with ExitStack() as stack:
        sim = stack.enter_context(
            start(_sim(bus, duration_s, "arm,mpc,irm,recorder"), ready="irmpc sim: ready")
        )
        rec = stack.enter_context(
            start([SVC, "recorder", "--out", str(out), *bus.connect_args()], ready="irmpc recorder: ready")
        )
        irm = stack.enter_context(
            start(
                [SVC, "irm", *bus.connect_args(), "--backend", "grid", "--map", str(grid_map)],
                ready="irmpc irm: ready",
                timeout_s=120,
                name="irm",
            )
        )
        arm = stack.enter_context(
            start(_arm(bus), ready="irmpc arm: ready", name="arm")
        )  # before the mpc: it then waits for the EE horizon from tick 0
        mpc = stack.enter_context(
            start(
                _mpc(bus, "--fallback-map", str(grid_map), *MPC_SLACK),
                ready="irmpc mpc: ready",
                timeout_s=120,
            )
        )
        summary = _finish(sim, [mpc, arm, irm], rec)
        mpc_summary = mpc.json_out()

    msgs = states(out, bus)
    n_ticks = int(round(duration_s * 1000))
    assert [m.tick for m in msgs] == list(range(n_ticks + 1))
    assert summary["counters"]["lockstep_timeouts"] == 0
    assert summary["counters"]["base_cmd_received"] >= n_ticks // PERIOD
    rms, mx = _ee_errors(sc, msgs)
    assert rms < 1e-3 and mx < 3e-3
    assert all(m.contacts == 0 for m in msgs)  # no robot contact (self or obstacle) at any tick
    # a command for every MPC tick, in time: the first one (from tick 0) takes effect one period later
    assert not any(m.base_holding for m in msgs[PERIOD + 1 :])

    plans = recorded(out, bus.key("mpc/plan"), pb.MpcPlan)
    mpc_ticks = list(range(0, n_ticks + 1, PERIOD))
    assert sorted({p.header.sim_time_ns // 1_000_000 for p in plans}) == mpc_ticks
    statuses = Counter(p.status for p in plans)
    fallbacks = Counter(p.fallback for p in plans)
    backends = Counter(p.irm_backend for p in plans)
    assert statuses == {"solved": len(plans)}
    assert backends == {"grid": len(plans)}  # the service's grid, or the in-process one standing in
    # with the budgets above a fallback is not expected; were the machine slow enough, only these may occur
    assert set(fallbacks) <= {"", "irm_timeout+last_map", "irm_timeout+grid"}, fallbacks
    assert all(len(p.x) == 21 and len(p.v) == 20 and len(p.ref_x) == 21 for p in plans)
    answers = recorded(out, bus.key("irm/answer"), pb.IrmAnswer)
    assert answers and all(a.status == "ok" and a.backend == "grid" for a in answers)

    base_travel_m = msgs[-1].base_x - msgs[0].base_x
    from irm_model.grid import GridBackend
    from services.experiments.metrics import irm_score_ratio

    ratio_mean, ratio_min, _ = irm_score_ratio(GridBackend.from_file(grid_map, ROBOT), sc, msgs)
    status = _last_status(out, bus, "mpc")
    print(
        f"\nmpc closed loop, {duration_s:.0f} s linear: EE RMS {rms * 1e3:.3f} mm, max {mx * 1e3:.3f} mm; "
        f"IRM score / best in slice (whole run) mean {ratio_mean:.3f}, min {ratio_min:.3f}; base x travel "
        f"{base_travel_m:.3f} m, end pose ({msgs[-1].base_x:.3f}, {msgs[-1].base_y:.3f}, "
        f"{msgs[-1].base_yaw:.3f}); plans {dict(statuses)}, fallbacks {dict(fallbacks)}; "
        f"timing [ms] {json.dumps(mpc_summary['timing_ms'])}; {summary['ticks_per_s']:.0f} lockstep ticks/s"
    )
    assert ratio_mean >= 0.8
    assert base_travel_m > 0.3  # the base followed the EE (it moves ~0.7 m in 8 s)
    assert status.counters["ticks"] == len(plans) and status.counters["irm_replies"] >= 1
    assert mpc_summary["ticks"] == len(plans)


@pytest.mark.slow
def test_without_the_irm_service_the_in_process_grid_answers_and_every_plan_names_it(tmp_path, grid_map):
    sc = load_scenario("linear")
    duration_s = 4.0
    bus, out = peer_bus(), tmp_path / "fallback.mcap"
    with ExitStack() as stack:
        sim = stack.enter_context(start(_sim(bus, duration_s, "arm,mpc,recorder"), ready="irmpc sim: ready"))
        rec = stack.enter_context(
            start([SVC, "recorder", "--out", str(out), *bus.connect_args()], ready="irmpc recorder: ready")
        )
        arm = stack.enter_context(
            start(_arm(bus), ready="irmpc arm: ready", name="arm")
        )  # before the mpc: it then waits for the EE horizon from tick 0
        mpc = stack.enter_context(
            start(
                _mpc(bus, "--fallback-map", str(grid_map), *MPC_SLACK),
                ready="irmpc mpc: ready",
                timeout_s=120,
            )
        )
        _finish(sim, [mpc, arm], rec)
    msgs = states(out, bus)
    rms, mx = _ee_errors(sc, msgs)
    assert rms < 1e-3 and mx < 3e-3
    plans = recorded(out, bus.key("mpc/plan"), pb.MpcPlan)
    assert len(plans) == int(duration_s * 1000) // PERIOD + 1
    assert {(p.status, p.fallback, p.irm_backend) for p in plans} == {("solved", "irm_absent+grid", "grid")}
    print(
        f"\nno irm service: EE RMS {rms * 1e3:.3f} mm, max {mx * 1e3:.3f} mm; {len(plans)} plans, all irm_absent+grid"
    )


# ---------------------------------------------------------------------------------------------- bad input

NAN_FROM_S, NAN_TO_S = 4.0, 5.0  # EE horizons with NaNs
WRONG_ROBOT_FROM_S = 5.0  # IRM answers for another robot from here on
STALE_AT_TICK = 5510  # after this state, a copy of an old MPC-tick state is published (stale)


class ScriptedPeers:
    """The test's participant (a mock node, dora-style): the EE horizon from the scenario on every MPC
    tick (NaN poses inside [NAN_FROM_S, NAN_TO_S)), an IRM answering with the analytic stand-in (another
    robot's hash from WRONG_ROBOT_FROM_S on), and one stale state. Holds `irm` and `script` tokens."""

    def __init__(self, session: zenoh.Session, bus: PeerBus) -> None:
        self.scenario = load_scenario("linear")
        self.irm = BackendIrm(AnalyticIrm(ROBOT.T_base_armbase, ROBOT.model_hash))
        self.lock = threading.Lock()
        self.old_state: pb.RobotState | None = None
        self.stale_sent = False
        self.answers = Counter()
        self.horizon_pub = Publisher(session, bus.key("arm/ee_horizon"), pb.EeHorizon, source="script")
        self.state_pub = Publisher(session, bus.key("sim/state"), pb.RobotState, source="script")
        self.subs = [session.declare_subscriber(bus.key("sim/state"), self._on_state)]
        self.qbl = serve(session, bus.key("irm/query"), self._answer)
        self.tokens = [
            declare_alive(session, bus.namespace, "irm"),
            declare_alive(session, bus.namespace, "script"),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        m = pb.RobotState()
        m.ParseFromString(sample.payload.to_bytes())
        if m.header.source != "sim":
            return
        if m.tick == PERIOD:
            self.old_state = m
        if m.tick == STALE_AT_TICK and self.old_state is not None and not self.stale_sent:
            self.stale_sent = True
            old = pb.RobotState()
            old.CopyFrom(self.old_state)
            old.header.source = "script"
            self.state_pub.put(old)  # tick 50 again, 5.5 s later: stale
        if m.tick % PERIOD:
            return
        t_ns = m.header.sim_time_ns
        h = pb.EeHorizon()
        h.header.sim_time_ns = t_ns
        nan = NAN_FROM_S * 1e9 <= t_ns < NAN_TO_S * 1e9
        for k in range(21):
            tk = t_ns + k * 100_000_000
            T = self.scenario.trajectory.sample_world_T(tk * 1e-9)
            if nan:
                T = T.copy()
                T[0, 3] = float("nan")
            matrix_to_pose(T, h.T_world_ee.add())
            h.sim_time_ns.append(tk)
        self.horizon_pub.put(h)

    def _answer(self, q: pb.IrmQuery) -> pb.IrmAnswer:
        T = np.stack([pose_to_matrix(p) for p in q.T_world_ee])
        b = np.stack((q.base_x, q.base_y, q.base_yaw), axis=1)
        g = self.irm(T, b)
        wrong = q.header.sim_time_ns >= WRONG_ROBOT_FROM_S * 1e9
        robot_hash = "0123456789abcdef" if wrong else ROBOT.model_hash
        with self.lock:
            self.answers["wrong_robot" if wrong else "ok"] += 1
        a = pb.IrmAnswer(backend="analytic", robot_hash=robot_hash, status="ok", query_seq=q.header.seq)
        a.header.sim_time_ns = q.header.sim_time_ns
        a.score.extend(g.score.tolist())
        a.grad_x.extend(g.grad[:, 0].tolist())
        a.grad_y.extend(g.grad[:, 1].tolist())
        a.grad_yaw.extend(g.grad[:, 2].tolist())
        a.centroid_x.extend(g.centroid[:, 0].tolist())
        a.centroid_y.extend(g.centroid[:, 1].tolist())
        a.centroid_yaw.extend(g.centroid[:, 2].tolist())
        return a

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.qbl.undeclare()
        for t in self.tokens:
            t.undeclare()


@pytest.mark.slow
def test_bad_input_is_refused_the_base_is_held_and_the_mpc_stays_alive(tmp_path):
    duration_s = 7.0
    bus, out = peer_bus(), tmp_path / "bad.mcap"
    with ExitStack() as stack:
        # no arm: the sim's watchdog holds the arm; the EE horizon comes from the scripted participant
        sim = stack.enter_context(
            start(_sim(bus, duration_s, "mpc,recorder,script"), ready="irmpc sim: ready")
        )
        rec = stack.enter_context(
            start([SVC, "recorder", "--out", str(out), *bus.connect_args()], ready="irmpc recorder: ready")
        )
        # each NaN horizon is rejected by the shell, so its tick waits this long before the last good one
        mpc_args = (*MPC_SLACK, "--horizon-source", "script", "--horizon-wait-ms", "2000")
        mpc = stack.enter_context(start(_mpc(bus, *mpc_args), ready="irmpc mpc: ready", timeout_s=120))
        session = stack.enter_context(open_session(bus.config()))
        script = ScriptedPeers(session, bus)
        stack.callback(script.close)
        assert sim.wait(240) == 0, sim.output()
        assert mpc.running()  # alive through all of it
        assert mpc.stop() == 0, mpc.output()
        mpc_summary = mpc.json_out()
        assert rec.stop() == 0

    plans = recorded(out, bus.key("mpc/plan"), pb.MpcPlan)
    cmds = recorded(out, bus.key("mpc/cmd_vel"), pb.BaseCmd)
    msgs = [m for m in states(out, bus) if m.header.source == "sim"]
    n_ticks = int(duration_s * 1000)
    by_tick: dict[int, list[pb.MpcPlan]] = {}
    for p in plans:
        by_tick.setdefault(p.header.sim_time_ns // 1_000_000, []).append(p)
    assert sorted(by_tick) == list(range(0, n_ticks + 1, PERIOD))  # a plan for every MPC tick
    assert len(cmds) == len(plans)  # and a command with each, refused or not
    # the stale state (tick 50 again, of the same run): rejected by the shell (services.bus.validate),
    # counted, never planned for
    c = mpc_summary["counters"]
    assert c[f"bad_input/tick_behind@{bus.key('sim/state')}"] == 1
    assert len(by_tick[PERIOD]) == 1 and by_tick[PERIOD][0].status == "solved"

    def phase(t0_s: float, t1_s: float) -> list[pb.MpcPlan]:
        ticks = [k for k in by_tick if t0_s * 1000 <= k < t1_s * 1000]
        return [p for k in sorted(ticks) for p in by_tick[k] if p.reason != "stale_state"]

    good = phase(0.0, NAN_FROM_S)
    assert {(p.status, p.fallback, p.irm_backend) for p in good} == {("solved", "", "analytic")}, [
        (p.header.sim_time_ns, p.status, p.reason) for p in good if p.status != "solved"
    ]
    # NaN horizons: rejected by the shell and counted; those ticks plan from the last good horizon
    nan = phase(NAN_FROM_S, NAN_TO_S)
    assert len(nan) == 20
    assert c[f"bad_input/not_finite@{bus.key('arm/ee_horizon')}"] == 20
    assert c["horizon_late"] > 0  # planned from the last good horizon instead
    assert not any(p.reason.startswith("bad_ee_horizon") for p in plans)
    # wrong-robot answers: refused by name; the last good map for up to irm.max_age_s, then hold
    wrong = phase(WRONG_ROBOT_FROM_S, duration_s + 1)
    assert wrong and all(p.fallback.startswith("irm_refused:wrong_robot:0123456789abcdef") for p in wrong)
    assert all(p.fallback.endswith(("+last_map", "+hold")) for p in wrong)
    held = [p for p in wrong if p.fallback.endswith("+hold")]
    assert held and all(p.irm_backend == "" for p in held)

    last_hold_s = min(p.header.sim_time_ns for p in held) * 1e-9
    x_hold = [m.base_x for m in msgs if m.header.sim_time_ns * 1e-9 >= last_hold_s + 1.0]
    assert max(x_hold) - min(x_hold) < 0.01  # holding position under "hold"
    print(
        f"\nbad input: {len(plans)} plans, statuses {dict(Counter(p.status for p in plans))}, fallbacks "
        f"{dict(Counter(p.fallback for p in plans))}; "
        f"IRM answers {dict(script.answers)}; mpc counters {mpc_summary['counters']}"
    )
