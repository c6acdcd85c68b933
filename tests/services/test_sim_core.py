"""services/sim/core.py's rules that both sim shells (the full sim and the base-only sim) take."""

from __future__ import annotations

import math

import pytest

from schemas import irmpc_pb2 as pb
from services.bus.validate import COMMAND_BEHIND_PERIODS, Rejected
from services.sim.core import SimServiceConfig, check_base_cmd_for


def _reason(msg: pb.BaseCmd, kind: str, newest: int, behind: int) -> str | None:
    try:
        check_base_cmd_for(msg, kind, newest, behind)
    except Rejected as exc:
        return exc.reason
    return None


def test_a_base_command_is_checked_for_speeds_sideways_motion_and_its_tick():
    assert _reason(pb.BaseCmd(v=0.2, omega=0.1, for_tick=100), "skid_steer", 100, 100) is None
    assert _reason(pb.BaseCmd(v=math.nan, for_tick=100), "skid_steer", 100, 100) == "not_finite"
    assert _reason(pb.BaseCmd(vy=0.1, for_tick=100), "omni", 100, 100) is None
    with pytest.raises(Rejected, match="for a skid_steer base, which cannot move sideways") as exc:
        check_base_cmd_for(pb.BaseCmd(vy=0.1, for_tick=100), "skid_steer", 100, 100)
    assert exc.value.reason == "bad_value"
    assert _reason(pb.BaseCmd(for_tick=101), "skid_steer", 100, 100) == "tick_ahead"
    assert _reason(pb.BaseCmd(for_tick=100), "skid_steer", 200, 100) is None
    assert _reason(pb.BaseCmd(for_tick=99), "skid_steer", 200, 100) == "tick_behind"


def test_the_settings_give_the_command_window_and_the_run_length():
    cfg = SimServiceConfig(mpc_period_ticks=50, base_cmd_delay_periods=1)
    assert cfg.behind_ticks() == (COMMAND_BEHIND_PERIODS + 1) * 50
    assert cfg.run_ticks(2.0, 1e-3) == 2000  # the scenario's duration when none is set
    assert SimServiceConfig(duration_s=0.5).run_ticks(2.0, 1e-3) == 500
    for endless in (0.0, -1.0, math.inf, math.nan):
        assert SimServiceConfig(duration_s=endless).run_ticks(2.0, 1e-3) is None
