"""The MPC core driven through whole bus ticks as the shell drives it, with no Zenoh: `begin` says what to
ask the IRM (or refuses), `finish` takes the answer or its absence and applies the fallback chain (last
answer, in-process source, hold); the prediction under the command delay is the core's."""

import numpy as np
import pytest

from schemas import irmpc_pb2 as pb
from services.mpc.core import BasePlan, BaseState, IrmRequest
from services.mpc.errors import MpcError
from services.mpc.messages import irm_guide, irm_query, wants_map
from services.planning import dynamics as dyn
from services.planning.horizon import Horizon
from services.planning.irm_guide import BackendIrm, IrmGuide
from tests.services.test_mpc_core import DT_NS, IRM, SCENARIO, horizon, make_core

DELAY_NS = 50_000_000


def bus_horizon(t_ns):
    return Horizon(t_ns, horizon(t_ns, n=8), np.zeros(3))


def answer_for(request: IrmRequest, src, robot_hash=None) -> IrmGuide:
    """What the irm service answers: values at the request's poses, no Hessian (as guide_from_answer)."""
    g = src(request.T_world_ee, request.base_xy_yaw, request.state.stamp_ns, DT_NS)
    return IrmGuide(
        base_xy_yaw=request.base_xy_yaw.copy(), score=g.score, grad=g.grad, centroid=g.centroid,
        stamp_ns=request.state.stamp_ns, dt_ns=DT_NS, backend=g.backend, robot_hash=robot_hash or g.robot_hash,
    )  # fmt: skip


def tick(core, measured, src, *, missing="", hz=True, now_ns=None, robot_hash=None):
    """One bus tick; returns (request or None, plan)."""
    start = core.begin(measured, bus_horizon(measured.stamp_ns) if hz else None, now_ns or measured.stamp_ns)
    if isinstance(start, BasePlan):
        return None, start
    guide = None if missing else answer_for(start, src, robot_hash)
    return start, core.finish(guide, missing)


@pytest.fixture
def core_src():
    core, cfg = make_core(["irm.max_age_s=0.25"])
    core.cmd_delay_ns = DELAY_NS
    return core, BackendIrm.from_config(IRM, cfg.irm)


def test_a_tick_asks_about_the_predicted_nominal_and_solves(core_src):
    core, src = core_src
    x = SCENARIO.base_start
    req, plan = tick(core, BaseState(0, *x), src)
    assert req.state.stamp_ns == DELAY_NS and req.without_answer == "hold"
    np.testing.assert_array_equal(req.state.pose, x)  # no command yet: the base stands
    assert req.times_ns.shape == (core.n_steps + 1,) and req.T_world_ee.shape == (core.n_steps + 1, 4, 4)
    assert plan.ok and plan.fallback == () and plan.stamp_ns == DELAY_NS
    # the next tick predicts under this tick's command, and asks about the rollout of the shifted plan
    req2, plan2 = tick(core, BaseState(DT_NS, *x), src)
    np.testing.assert_array_equal(req2.state.pose, dyn.step(x, plan.cmd, DELAY_NS * 1e-9))
    np.testing.assert_array_equal(req2.state.twist, plan.cmd)
    assert req2.without_answer == "last_map" and plan2.ok


def test_each_fallback_of_a_missing_answer(core_src):
    core, src = core_src
    x = SCENARIO.base_start
    _, p = tick(core, BaseState(0, *x), src, missing="irm_absent")
    assert p.fallback == ("irm_absent", "hold") and p.ok and p.irm_backend == ""
    tick(core, BaseState(DT_NS, *x), src)
    req, p = tick(core, BaseState(2 * DT_NS, *x), src, missing="irm_timeout")
    assert req.without_answer == "last_map" and p.fallback == ("irm_timeout", "last_map")
    # older than irm.max_age_s: the in-process source, when there is one
    req, p = tick(core, BaseState(5 * DT_NS, *x), src, missing="irm_timeout")
    assert req.without_answer == "hold" and p.fallback == ("irm_timeout", "hold")
    core.fallback_irm = src
    req, p = tick(core, BaseState(6 * DT_NS, *x), src, missing="irm_timeout")
    assert req.without_answer == "fallback" and p.fallback == ("irm_timeout", "analytic") and p.ok
    # an answer for another robot is refused by name, then the chain
    _, p = tick(core, BaseState(7 * DT_NS, *x), src, robot_hash="0123456789abcdef")
    assert p.fallback == ("irm_refused:wrong_robot:0123456789abcdef", "analytic")


def test_each_refusal_ends_the_tick_without_a_request(core_src):
    core, src = core_src
    x = SCENARIO.base_start
    tick(core, BaseState(2 * DT_NS, *x), src)
    cases = [
        (dict(measured=BaseState(3 * DT_NS, np.nan, 0.0, 0.0)), "bad_state", ("hold",)),
        (dict(measured=BaseState(3 * DT_NS, *x), now_ns=3 * DT_NS + int(0.3e9)), "stale_state", ("hold",)),
        (dict(measured=BaseState(DT_NS, *x)), "stale_state", ("hold",)),  # older than the last
        (
            dict(measured=BaseState(3 * DT_NS, *x), hz=False),
            "bad_ee_horizon:shape",
            ("no_ee_horizon", "hold"),
        ),
    ]
    for kw, reason, fallback in cases:
        req, p = tick(core, src=src, **kw)
        assert req is None and p.status == "refused" and p.reason.startswith(reason), (kw, p.reason)
        assert p.fallback == fallback and np.all(np.isfinite(p.cmd))
        with pytest.raises(MpcError, match="begin"):
            core.finish(None)  # a refusal ends the tick
    # the base brakes under refusals, then plans again
    _, p = tick(core, BaseState(4 * DT_NS, *x), src)
    assert p.ok


def test_bus_ticks_equal_in_process_steps_from_the_predicted_state(core_src):
    """begin/finish is step() from the predicted state and the extended horizon, float for float."""
    core, src = core_src
    ref, _ = make_core(["irm.max_age_s=0.25"])
    x = SCENARIO.base_start.copy()
    last = np.zeros(2)
    for i in range(15):
        t = i * DT_NS
        missing = "irm_timeout" if i % 4 == 3 else ""
        req, p = tick(core, BaseState(t, *x), src, missing=missing)
        state = BaseState(t + DELAY_NS, *dyn.step(x, last, DELAY_NS * 1e-9), *last)
        ee = bus_horizon(t).extended(state.stamp_ns + core.dt_ns * core.n_steps, core.dt_ns)
        _, _, x_nom = ref.nominal(state)
        guide = None if missing else answer_for(req, src)
        np.testing.assert_array_equal(x_nom, req.base_xy_yaw)
        q = ref.step(state, ee, guide, now_ns=t)
        np.testing.assert_array_equal(p.states, q.states)
        np.testing.assert_array_equal(p.cmd, q.cmd)
        assert p.fallback == ((missing,) if missing else ()) + q.fallback
        last = p.cmd.copy()
        x = dyn.step(x, last, DT_NS * 1e-9)


def test_tick_is_begin_the_query_and_finish(core_src):
    """`MpcCore.tick` (what the service and the in-process runner run) equals begin/finish by hand, asks
    once per tick that is not refused, and hands the answer's absence and why to the fallback chain."""
    core, src = core_src
    ref, _ = make_core(["irm.max_age_s=0.25"])
    ref.cmd_delay_ns = DELAY_NS
    x = SCENARIO.base_start.copy()
    for i in range(8):
        t = i * DT_NS
        missing = "irm_timeout" if i % 3 == 2 else ""
        asked = []

        def ask(request, missing=missing, asked=asked):
            asked.append(request)
            return (None, missing) if missing else (answer_for(request, src), "")

        hz = i != 5  # tick 5 has no horizon: refused, nothing asked
        p = core.tick(BaseState(t, *x), bus_horizon(t) if hz else None, t, ask)
        req, q = tick(ref, BaseState(t, *x), src, missing=missing, hz=hz)
        assert len(asked) == (0 if req is None else 1)
        if req is not None:
            np.testing.assert_array_equal(asked[0].base_xy_yaw, req.base_xy_yaw)
        np.testing.assert_array_equal(p.states, q.states)
        np.testing.assert_array_equal(p.cmd, q.cmd)
        assert (p.status, p.fallback) == (q.status, q.fallback)
        x = dyn.step(x, p.cmd, DT_NS * 1e-9)


def test_the_query_and_guide_of_a_request_round_trip_through_the_messages(core_src):
    core, src = core_src
    req = core.begin(BaseState(0, *SCENARIO.base_start), bus_horizon(0), 0)
    q = irm_query(req, 3, core.robot_hash, 0.3, 0, want_map=wants_map(40, 20), map_radius_m=0.5)
    assert (q.header.seq, q.header.sim_time_ns, q.header.source, q.want_map, q.map_radius_m) == (
        3,
        0,
        "mpc",
        True,
        0.5,
    )
    assert len(q.T_world_ee) == len(req.times_ns) and list(q.sim_time_ns) == req.times_ns.tolist()
    assert not wants_map(41, 20) and not wants_map(0, 0)
    g = answer_for(req, src)
    answer = pb.IrmAnswer(query_seq=3, robot_hash=g.robot_hash, backend=g.backend, status="ok")
    answer.score.extend(g.score.tolist())
    for i, name in enumerate(("x", "y", "yaw")):
        getattr(answer, f"grad_{name}").extend(g.grad[:, i].tolist())
        getattr(answer, f"centroid_{name}").extend(g.centroid[:, i].tolist())
    guide, why = irm_guide(answer, q, req, core.dt_ns)
    assert why == "" and guide.stamp_ns == req.state.stamp_ns
    np.testing.assert_array_equal(guide.centroid, g.centroid)
    np.testing.assert_array_equal(guide.base_xy_yaw, req.base_xy_yaw)
    core.finish(guide)


def test_query_encoding_is_matrix_to_pose_and_the_answer_decoding_keeps_its_values():
    from scipy.spatial.transform import Rotation

    from services.mpc.messages import build_query, guide_from_answer
    from services.planning.horizon import matrix_to_pose

    rng = np.random.default_rng(3)
    K = 40
    T = np.tile(np.eye(4), (K, 1, 1))
    T[:, :3, :3] = Rotation.random(K, random_state=4).as_matrix()
    T[:4, :3, :3] = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    T[:, :3, 3] = rng.normal(size=(K, 3))
    base = rng.normal(size=(K, 3))
    times = 5 + 100 * np.arange(K, dtype=np.int64)
    q = build_query(7, "h", 5, times, T, base, 0.3)
    for k in range(K):
        want = matrix_to_pose(T[k], pb.Pose())
        got = q.T_world_ee[k]
        for f in ("x", "y", "z", "qw", "qx", "qy", "qz"):
            a, b = getattr(got, f), getattr(want, f)
            assert a == b and np.signbit(a) == np.signbit(b), (k, f)
    assert list(q.sim_time_ns) == times.tolist()
    ans = pb.IrmAnswer(query_seq=7, backend="grid", robot_hash="h")
    vals = rng.normal(size=(7, K))
    for name, v in zip(
        ("score", "grad_x", "grad_y", "grad_yaw", "centroid_x", "centroid_y", "centroid_yaw"),
        vals,
        strict=True,
    ):
        getattr(ans, name).extend(v.tolist())
    guide, why = guide_from_answer(ans, q, base, 5, 100)
    assert why == ""
    np.testing.assert_array_equal(guide.score, vals[0])
    np.testing.assert_array_equal(guide.grad, vals[1:4].T)
    np.testing.assert_array_equal(guide.centroid, vals[4:].T)
    assert guide.grad.flags.c_contiguous and guide.centroid.flags.c_contiguous
