"""Attacks on a real pipeline (issue #16): a short lockstep `linear` run with irm-grid, once unmolested and
once per group of attacks, each injected by a Zenoh session of this test's own at a sim tick it saw on the
bus (never by a wall-clock sleep). Every attacked run must give the same EE figures as the unmolested one
(lockstep: exactly), and every bad sample must be counted, by reason and key, in the status (or summary)
of each service that consumes its key."""

from __future__ import annotations

import json
import math
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas import codec
from schemas import irmpc_pb2 as pb
from services.bus import BusConfig, open_session
from services.experiments.runner import RunSettings, run_experiment
from services.replay import read_recording
from sim.robot import load_robot
from tests.figures import figure_differences, float_level

pytestmark = pytest.mark.slow

ROBOT = load_robot()
DURATION_S = 3.0
INJECT_AT_TICK = 1500  # the first state seen at or after it triggers the attack
SETTLE_TICKS = 300  # the attack session stays until the sim is this far past the injection
FLOOD = 100  # random payloads per key
U64_MAX = 2**64 - 1
EE_FIGURES = (
    "ticks",
    "completed",
    "success",
    "ee_pos_rms_m",
    "ee_pos_max_m",
    "ee_rot_rms_rad",
    "ee_rot_max_rad",
    "manip_mean",
    "manip_min",
    "base_path_m",
    "arm_hold_ticks",
    "base_hold_ticks",
)


class Attack:
    """Injects `inject(att)` once the sim's state of INJECT_AT_TICK (or a later one) is on the bus; counts
    what it sent per key (`sent[topic]`), for the services' counters to be checked against."""

    def __init__(self, inject) -> None:
        self.inject = inject
        self.sent: dict[str, int] = {}
        self.session: zenoh.Session | None = None
        self.robot = ""
        self.state: pb.RobotState | None = None  # the state the attack was triggered by
        self._cond = threading.Condition()
        self._tick = -1
        self.rng = np.random.default_rng(16)

    def key(self, topic: str) -> str:
        return f"irmpc/{self.robot}/{topic}"

    def put(self, topic: str, payload: bytes, encoding: str | None, *, bad: bool = True) -> None:
        kw = {} if encoding is None else {"encoding": zenoh.Encoding(encoding)}
        self.session.put(self.key(topic), payload, **kw)
        if bad:
            self.sent[topic] = self.sent.get(topic, 0) + 1

    def put_msg(self, topic: str, msg, encoding_of=None) -> None:
        self.put(topic, msg.SerializeToString(), codec.encoding_for(encoding_of or msg))

    def flood(self, topic: str, msg_type) -> None:
        for _ in range(FLOOD):
            n = int(self.rng.integers(1, 300))
            payload = self.rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
            self.put(topic, payload, codec.encoding_for(msg_type))

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = pb.RobotState()
        try:
            msg.ParseFromString(sample.payload.to_bytes())
        except Exception:
            return  # our own garbage on the key
        if msg.header.source != "sim" or len(msg.q) != 7:
            return
        with self._cond:
            if msg.tick > self._tick and msg.tick < 10**8:
                self._tick = int(msg.tick)
                if self.state is None and msg.tick >= INJECT_AT_TICK:
                    self.state = msg
            self._cond.notify_all()

    def _wait_tick(self, tick: int) -> None:
        end = time.monotonic() + 300.0  # a safety net for a run that died; the test fails then anyway
        with self._cond:
            while self._tick < tick:
                if time.monotonic() > end:
                    raise RuntimeError(f"the sim never reached tick {tick} (last seen {self._tick})")
                self._cond.wait(0.5)

    def during(self, stack: ExitStack):
        def run(procs, cmds, out_dir) -> None:
            argv = cmds["sim"]
            endpoint = argv[argv.index("--listen") + 1]
            self.robot = argv[argv.index("--namespace") + 1]
            cfg = BusConfig(mode="peer", connect=[endpoint], namespace=self.robot)
            self.session = stack.enter_context(open_session(cfg))
            stack.callback(self.session.declare_subscriber(self.key("sim/state"), self._on_state).undeclare)
            self._wait_tick(INJECT_AT_TICK)
            self.inject(self)
            self._wait_tick(self.state.tick + SETTLE_TICKS)

        return run


def bad_counts(counters: dict, key: str) -> dict[str, int]:
    """{reason: n} of the `bad_input/<reason>@<key>` counters."""
    out = {}
    for name, n in counters.items():
        if name.startswith("bad_input/") and name.endswith("@" + key):
            out[name[len("bad_input/") : -len("@" + key)]] = int(n)
    return out


def run(tmp_path: Path, name: str, small_map_path: Path, attack: Attack | None):
    settings = RunSettings(duration_s=DURATION_S, irm_map=small_map_path)
    with ExitStack() as stack:
        during = attack.during(stack) if attack is not None else None
        result = run_experiment("linear", "irm-grid", tmp_path / name, settings, during=during)
    rec = read_recording(result.recording, settings.robot)
    status = {}
    for service in ("arm", "mpc", "irm"):
        msgs = rec.get(f"{service}/status")
        status[service] = dict(msgs[-1].counters) if msgs else {}
    status["sim"] = result.sim_summary["counters"]
    mpc_log = (tmp_path / name / "logs" / "mpc.log").read_text().splitlines()
    summaries = [x.partition("] ")[2] for x in mpc_log if x.startswith("[out] {")]  # the Proc's log
    status["mpc_summary"] = json.loads(summaries[-1])["counters"]
    figures = {k: result.figures.as_dict()[k] for k in EE_FIGURES}
    return figures, status


@pytest.fixture(scope="module")
def unmolested(tmp_path_factory, small_map_path):
    figures, status = run(tmp_path_factory.mktemp("clean"), "clean", small_map_path, None)
    assert figures["completed"] and figures["success"] and figures["ee_pos_rms_m"] < 1e-3
    for service in ("sim", "arm", "mpc_summary", "irm"):
        assert not [k for k in status[service] if k.startswith("bad_input/")], (service, status[service])
    return figures


def _commands(att: Attack) -> None:
    """Every command the sim takes, bad in each way: ticks far ahead and far behind, NaN / inf / huge,
    wrong lengths, random bytes, missing and wrong encodings, another type's valid message."""
    tick = int(att.state.tick)
    tau = [0.0] * 7
    att.put_msg("arm/torque", pb.ArmTorque(tau=tau, for_tick=U64_MAX))
    att.put_msg("arm/torque", pb.ArmTorque(tau=tau, for_tick=0))
    att.put_msg("arm/torque", pb.ArmTorque(tau=[math.nan] * 7, for_tick=tick))
    att.put_msg("arm/torque", pb.ArmTorque(tau=[0, 0, math.inf, 0, 0, 0, 0], for_tick=tick))
    att.put_msg("arm/torque", pb.ArmTorque(tau=[1e308] * 7, for_tick=tick))
    att.put_msg("arm/torque", pb.ArmTorque(tau=[0.0] * 6, for_tick=tick))
    att.put("arm/torque", pb.ArmTorque(tau=tau, for_tick=tick).SerializeToString(), None)  # no encoding
    att.put_msg("arm/torque", pb.ArmTorque(tau=tau, for_tick=tick), pb.BaseCmd)  # another type's encoding
    att.put_msg("arm/torque", att.state)  # another type, with its own encoding
    att.put_msg("mpc/cmd_vel", pb.BaseCmd(v=0.1, for_tick=U64_MAX))
    att.put_msg("mpc/cmd_vel", pb.BaseCmd(v=0.1, for_tick=0))
    att.put_msg("mpc/cmd_vel", pb.BaseCmd(v=math.nan, for_tick=tick))
    att.put_msg("mpc/cmd_vel", pb.BaseCmd(omega=-math.inf, for_tick=tick))
    att.put_msg("mpc/cmd_vel", pb.BaseCmd(v=1e308, for_tick=tick))
    att.put("mpc/cmd_vel", pb.BaseCmd(v=0.1, for_tick=tick).SerializeToString(), None)
    att.put_msg("mpc/cmd_vel", pb.BaseCmd(v=0.1, for_tick=tick), pb.ArmTorque)
    att.put_msg("mpc/cmd_vel", pb.ArmTorque(tau=tau, for_tick=tick), pb.BaseCmd)  # another type, parsed
    att.flood("arm/torque", pb.ArmTorque)
    att.flood("mpc/cmd_vel", pb.BaseCmd)


def test_bad_commands_change_nothing_and_are_counted(tmp_path, small_map_path, unmolested):
    att = Attack(_commands)
    figures, status = run(tmp_path, "commands", small_map_path, att)
    print("float-level differences:", float_level(unmolested, figures))
    assert not figure_differences(unmolested, figures), figure_differences(unmolested, figures)
    sim = status["sim"]
    torque = bad_counts(sim, att.key("arm/torque"))
    cmd = bad_counts(sim, att.key("mpc/cmd_vel"))
    print("sim rejections:", torque, cmd)
    assert sum(torque.values()) == att.sent["arm/torque"] and sum(cmd.values()) == att.sent["mpc/cmd_vel"]
    assert torque["tick_ahead"] >= 1 and torque["tick_behind"] >= 1 and torque["not_finite"] >= 2
    assert torque["huge"] >= 1 and torque["length"] >= 1 and torque["encoding"] >= 3
    assert cmd["tick_ahead"] >= 1 and cmd["tick_behind"] >= 1 and cmd["not_finite"] >= 2
    assert cmd["huge"] >= 1 and cmd["encoding"] >= 2
    assert sim["torque_skipped"] == 0 and sim["base_cmd_skipped"] == 0 and sim["lockstep_timeouts"] == 0


def _states_and_floods(att: Attack) -> None:
    """States that do not continue the sim's run (far ahead, a stray tick 0), bad states, random bytes
    on every key the services consume, bad horizons, and bad IRM queries."""
    far = pb.RobotState()
    far.CopyFrom(att.state)
    far.tick += 10**9
    att.put_msg("sim/state", far)
    stray = pb.RobotState()
    stray.CopyFrom(att.state)
    stray.tick = 0  # looks like a restart, but the run_id says it is not one
    att.put_msg("sim/state", stray)
    nan = pb.RobotState()
    nan.CopyFrom(att.state)
    nan.q[3] = math.nan
    att.put_msg("sim/state", nan)
    short = pb.RobotState()
    short.CopyFrom(att.state)
    del short.qd[6]
    att.put_msg("sim/state", short)
    att.put("sim/state", att.state.SerializeToString(), None)
    att.put_msg("sim/state", att.state, pb.ArmTorque)
    att.flood("sim/state", pb.RobotState)
    h = pb.EeHorizon()
    h.header.sim_time_ns = 2**62
    for k in range(3):
        h.T_world_ee.add(qw=1.0, x=float(k))
        h.sim_time_ns.append(2**62 + k)
    att.put_msg("arm/ee_horizon", h)
    h.header.sim_time_ns = att.state.header.sim_time_ns
    h.T_world_ee[1].z = math.inf
    att.put_msg("arm/ee_horizon", h)
    att.flood("arm/ee_horizon", pb.EeHorizon)
    att.flood("planner/joint_plan", pb.JointPlan)
    for payload in (b"\xff\xff\xff\xff\x01",):  # bytes that do not decode as an IrmQuery
        list(att.session.get(att.key("irm/query"), payload=payload, encoding=codec.encoding_for(pb.IrmQuery)))
    big = pb.IrmQuery(robot_hash=ROBOT.model_hash, sigma_m=0.3, want_map=True, map_radius_m=20.0)
    big.T_world_ee.add(x=0.8, z=0.6, qx=1.0)
    big.base_x.append(0.0), big.base_y.append(0.0), big.base_yaw.append(0.0)
    replies = list(att.session.get(att.key("irm/query"), payload=big.SerializeToString(),
                                   encoding=codec.encoding_for(pb.IrmQuery), timeout=30))  # fmt: skip
    answer = codec.decode(
        att.key("irm/query"), replies[0].ok.payload.to_bytes(), replies[0].ok.encoding, reply=True
    )
    att.big_answer = answer


def test_bad_states_floods_and_queries_change_nothing_and_are_counted(tmp_path, small_map_path, unmolested):
    att = Attack(_states_and_floods)
    figures, status = run(tmp_path, "states", small_map_path, att)
    print("float-level differences:", float_level(unmolested, figures))
    assert not figure_differences(unmolested, figures), figure_differences(unmolested, figures)
    state_key = att.key("sim/state")
    for service in ("arm", "mpc", "mpc_summary"):
        got = bad_counts(status[service], state_key)
        print(service, "rejections of states:", got)
        assert sum(got.values()) == att.sent["sim/state"], (service, got)
        assert got["tick_ahead"] >= 1 and got["tick_behind"] >= 1 and got["not_finite"] >= 1
        assert got["length"] >= 1 and got["encoding"] >= 2
    assert status["mpc"].get("restarts", 0) == 0 and status["arm"]["resets"] == 0
    horizons = bad_counts(status["mpc"], att.key("arm/ee_horizon"))
    assert sum(horizons.values()) == att.sent["arm/ee_horizon"] and horizons["tick_ahead"] == 1, horizons
    plans = bad_counts(status["arm"], att.key("planner/joint_plan"))
    assert sum(plans.values()) == att.sent["planner/joint_plan"], plans
    irm = status["irm"]
    assert bad_counts(irm, att.key("irm/query")) == {"decode": 1}
    assert irm["limit/map_radius_m"] == 1
    assert att.big_answer.status == "error"
    assert "map_radius_m = 20 m exceeds the limit 3 m" in att.big_answer.fallback_reason
    assert len(att.big_answer.map.cells) == 0
