"""The sim's frame publisher (sim/tf off the tick's critical path): each submitted state's frames go out,
computed from the state as it was submitted, and `close()` publishes what is still queued."""

from __future__ import annotations

import numpy as np

from schemas import irmpc_pb2 as pb
from services.sim.service import FramePublisher, frame_transforms


class _Recorder:
    """Stands in for the sim/tf Publisher: keeps what was put."""

    def __init__(self) -> None:
        self.frames: list = []

    def put(self, msg) -> bytes:
        self.frames.append(msg)
        return msg.SerializeToString()


def _state(tick: int, x_m: float) -> pb.RobotState:
    s = pb.RobotState(tick=tick, base_x=x_m, base_y=0.5, base_yaw=0.3)
    s.header.sim_time_ns = tick * 1_000_000
    s.T_world_ee.x, s.T_world_ee.y, s.T_world_ee.z, s.T_world_ee.qw = x_m + 0.6, 0.5, 0.9, 1.0
    return s


def test_every_submitted_state_gets_its_own_frames_and_close_flushes_the_queue():
    T_base_armbase = np.eye(4)
    T_base_armbase[:3, 3] = (0.2, 0.0, 0.35)
    out = _Recorder()
    frames = FramePublisher(out, T_base_armbase)
    msg = _state(0, 1.0)
    expected = []
    for tick in range(0, 200, 20):
        msg.CopyFrom(_state(tick, 1.0 + 0.01 * tick))
        expected += frame_transforms(msg, T_base_armbase)
        frames.submit(msg)
        msg.base_x = -99.0  # the service reuses its message at once: the frames are the submitted state's
    frames.close()
    assert [f.SerializeToString() for f in out.frames] == [f.SerializeToString() for f in expected]
    assert len(out.frames) == 3 * 10
