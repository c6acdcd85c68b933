"""The fault-matrix measurements on scripted state streams, and the driver with a scripted run."""

from contextlib import contextmanager

from services.faults import Fault, StateSample, default_faults, lost_in, measure, run_matrix

MS = 1_000_000


def _stream(spec):
    """[(t_ms, seq, arm_holding, base_holding), ...] -> samples."""
    return [StateSample(t * MS, seq, a, b) for t, seq, a, b in spec]


def test_arm_kill_holds_then_resumes():
    s = _stream([(0, 0, 0, 0), (10, 1, 0, 0), (60, 2, 1, 0), (70, 3, 1, 0), (900, 4, 0, 0)])
    r = measure(Fault("arm"), s, fault_wall_ns=10 * MS)
    assert (r.hold_ms, r.resume_ms, r.messages_lost) == (50.0, 890.0, 0)
    assert r.as_json() == {"fault": "sigkill:arm", "hold_ms": 50.0, "resume_ms": 890.0, "messages_lost": 0}


def test_a_one_tick_gap_in_the_hold_is_not_a_resume_when_settling():
    # a late torque holds one tick right at the kill, the fault's hold follows after a 4 ms gap
    s = _stream([(0, 0, 0, 0), (10, 1, 1, 0), (11, 2, 0, 0), (15, 3, 1, 0), (815, 4, 0, 0), (900, 5, 1, 0)])
    first = measure(Fault("router"), s, fault_wall_ns=10 * MS)
    assert (first.hold_ms, first.resume_ms) == (0.0, 1.0)
    settled = measure(Fault("router"), s, fault_wall_ns=10 * MS, settle_ms=20.0)
    assert (settled.hold_ms, settled.resume_ms) == (0.0, 805.0)


def test_recorder_kill_never_holds_and_counts_the_gap():
    s = _stream([(0, 0, 0, 0), (1, 1, 0, 0), (80, 81, 0, 0), (81, 82, 0, 0)])
    r = measure(Fault("recorder"), s, fault_wall_ns=1 * MS)
    assert r.hold_ms is None and r.resume_ms is None and r.messages_lost == 79


def test_sim_restart_starts_a_new_sequence_and_is_no_loss():
    s = _stream([(0, 10, 0, 0), (1, 11, 0, 0), (2000, 0, 0, 0), (2001, 1, 0, 0)])
    assert lost_in(s) == 0
    r = measure(Fault("sim"), s, fault_wall_ns=1 * MS + 1)
    assert r.hold_ms is None and r.resume_ms == 1999.0


def test_run_matrix_kills_each_service_once_at_its_time():
    killed = []

    class Run:
        def __init__(self, fault):
            self.fault = fault

        def wait_sim_time(self, t_s, timeout_s):
            assert t_s == self.fault.at_s

        def kill(self, service):
            killed.append(service)
            return 100 * MS

        def wait_done(self, timeout_s):
            pass

        def states(self):
            return _stream([(99, 0, 0, 0), (130, 1, 0, 1), (400, 2, 0, 0)])

        def events(self):
            return [{"service": self.fault.service, "what": "restarted"}]

    @contextmanager
    def start_run(fault):
        yield Run(fault)

    reports = run_matrix(start_run, default_faults(at_s=2.0))
    assert killed == ["sim", "arm", "irm", "mpc", "recorder", "router"]
    assert [r.fault for r in reports] == [f"sigkill:{s}" for s in killed]
    assert reports[1].hold_ms == 30.0 and reports[1].resume_ms == 300.0
    assert reports[1].detail["events"] == [{"service": "arm", "what": "restarted"}]


def test_stood_counts_the_gap_that_begins_at_the_last_state_before_the_kill():
    """The sim published tick 2 just before the kill and stood from there until the restarted arm
    answered: that gap straddles the kill and is the one the bench reports."""
    from types import SimpleNamespace

    from services.bench.faults import _stood_wall_ms

    def state(sim_ms, wall_ms):
        return SimpleNamespace(header=SimpleNamespace(sim_time_ns=sim_ms * MS, wall_time_ns=wall_ms * MS))

    walls = [(0, 0), (1, 1), (2, 2), (3, 1500), (4, 1501), (5, 1510)]
    states = [state(s, w) for s, w in reversed(walls)]  # recorded order need not be sim order
    assert _stood_wall_ms(states, t_kill_ns=3 * MS) == 1498.0
    # a sim that stepped on after the kill: the stand is found among the later states too
    walls = [(0, 0), (1, 1), (2, 5), (3, 6), (4, 1300), (5, 1301)]
    assert _stood_wall_ms([state(s, w) for s, w in walls], t_kill_ns=3 * MS) == 1294.0
    assert _stood_wall_ms([state(0, 0)], t_kill_ns=3 * MS) is None
