"""services.bus.decode_checked: decode a sample (its encoding must name the type), check it with the
service's own parser, count the bad by reason and key."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import zenoh

from schemas import codec
from schemas import irmpc_pb2 as pb
from services.bus import BadInput, decode_checked

KEY = "irmpc/r/planner/joint_plan"


def _sample(
    payload: bytes,
    kind: zenoh.SampleKind = zenoh.SampleKind.PUT,
    encoding: str = codec.encoding_for(pb.JointPlan),
) -> SimpleNamespace:
    return SimpleNamespace(
        kind=kind, key_expr=KEY, encoding=encoding, payload=SimpleNamespace(to_bytes=lambda: payload)
    )


def _planner(msg: pb.JointPlan) -> str:
    if not msg.planner:
        raise ValueError("no planner named")
    return msg.planner


def test_decode_checked_converts_good_samples_and_counts_bad_ones():
    bad = BadInput()
    good = pb.JointPlan(planner="wholebody").SerializeToString()
    assert decode_checked(_sample(good), pb.JointPlan, bad, _planner) == "wholebody"
    assert bad.counts() == {}
    assert decode_checked(_sample(good, zenoh.SampleKind.DELETE), pb.JointPlan, bad, _planner) is None
    assert bad.counts() == {}
    assert decode_checked(_sample(b"\xff\xff"), pb.JointPlan, bad, _planner) is None
    assert bad.reasons()[f"decode@{KEY}"].startswith("not a JointPlan")
    assert decode_checked(_sample(pb.JointPlan().SerializeToString()), pb.JointPlan, bad, _planner) is None
    assert decode_checked(_sample(good, encoding="zenoh/bytes"), pb.JointPlan, bad, _planner) is None
    assert (
        decode_checked(_sample(good, encoding=codec.encoding_for(pb.BaseCmd)), pb.JointPlan, bad, _planner)
        is None
    )
    assert bad.counts() == {f"decode@{KEY}": 1, f"bad_value@{KEY}": 1, f"encoding@{KEY}": 2}


def test_decode_checked_lets_other_errors_through():
    def broken(msg: pb.JointPlan) -> None:
        raise KeyError("a bug, not bad input")

    bad = BadInput()
    with pytest.raises(KeyError):  # not one of the errors that mean bad input
        decode_checked(_sample(b""), pb.JointPlan, bad, broken)
    assert bad.counts() == {}
