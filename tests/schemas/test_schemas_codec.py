"""Codec and registry: every message type round-trips; bad input raises a SchemaError that says why."""

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from schemas import codec, registry
from schemas import foxglove as fg
from schemas import irmpc_pb2 as pb
from schemas.errors import SchemaError
from schemas.examples import example, example_topics

ROBOT = "r1"


@pytest.mark.parametrize("topic_name", example_topics())
def test_every_example_round_trips(topic_name):
    msg = example(topic_name)
    payload, encoding = codec.encode(msg)
    assert encoding == f"application/protobuf;{msg.DESCRIPTOR.full_name}"
    key = registry.key(ROBOT, topic_name)
    back = codec.decode(key, payload, encoding)
    assert back == msg
    if not msg.DESCRIPTOR.full_name.startswith("irmpc."):
        return  # the Foxglove examples fill what this project uses of them
    # every field set: nothing of our own examples is at its default
    unset = {f.name for f in msg.DESCRIPTOR.fields} - {f.name for f, _ in msg.ListFields()}
    assert not unset, f"{topic_name}: fields at their default: {sorted(unset)}"


def test_every_topic_has_an_example_and_decodes_as_registered():
    covered = set(example_topics())
    assert set(registry.TOPICS) <= covered
    for name, t in registry.TOPICS.items():
        assert isinstance(example(name), t.msg_type)


def test_query_reply_decodes_as_reply_type():
    ans = example("irm/answer")
    payload, encoding = codec.encode(ans)
    back = codec.decode(registry.key(ROBOT, "irm/query"), payload, encoding, reply=True)
    assert back == ans


def test_encoding_without_type_is_accepted():
    payload, _ = codec.encode(example("sim/state"))
    assert codec.decode(registry.key(ROBOT, "sim/state"), payload, "application/protobuf").tick == 1


def test_undecodable_payload():
    key = registry.key(ROBOT, "sim/state")
    with pytest.raises(SchemaError) as err:
        codec.decode(key, b"\xff\xff\xff\xff", codec.encoding_for(pb.RobotState))
    assert err.value.key == key
    assert err.value.expected == "irmpc.v1.RobotState"
    assert "does not decode" in err.value.reason
    assert key in str(err.value) and "irmpc.v1.RobotState" in str(err.value)


def test_wrong_type_on_key():
    payload, encoding = codec.encode(example("arm/torque"))
    with pytest.raises(SchemaError, match="wrong type 'irmpc.v1.ArmTorque'") as err:
        codec.decode(registry.key(ROBOT, "sim/state"), payload, encoding)
    assert err.value.expected == "irmpc.v1.RobotState"


def test_unknown_key_lists_valid_topics():
    with pytest.raises(SchemaError) as err:
        codec.decode(f"irmpc/{ROBOT}/foo/bar", b"", "application/protobuf")
    assert "sim/state" in err.value.reason and "irm/query" in err.value.reason
    with pytest.raises(SchemaError, match="irmpc/<robot>/<module>/<topic>"):
        registry.parse_key("irmpc/r1/too/many/chunks")
    with pytest.raises(SchemaError, match="not of the form"):
        registry.parse_key("other/r1/sim/state")


def test_non_protobuf_encoding():
    with pytest.raises(SchemaError, match="is not application/protobuf"):
        codec.decode(registry.key(ROBOT, "sim/state"), b"", "zenoh/bytes")


def test_any_module_status_is_service_status():
    assert registry.topic_for_key("irmpc/r1/whatever/status").msg_type is pb.ServiceStatus
    with pytest.raises(SchemaError):
        registry.key("bad/robot", "sim/state")


def test_unknown_type_name_lists_known():
    with pytest.raises(SchemaError, match="irmpc.v1.RobotState"):
        codec.message_type("irmpc.v1.Nope")


@pytest.mark.parametrize("topic_name", sorted(registry.TOPICS))
def test_file_descriptor_set_is_self_contained(topic_name):
    """An MCAP reader rebuilds the type from the embedded FileDescriptorSet alone and decodes the bytes."""
    msg = example(topic_name)
    fds = descriptor_pb2.FileDescriptorSet.FromString(codec.file_descriptor_set(msg))
    pool = descriptor_pool.DescriptorPool()
    for file_proto in fds.file:  # dependencies come first
        pool.Add(file_proto)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(msg.DESCRIPTOR.full_name))
    back = cls.FromString(msg.SerializeToString())
    assert back.SerializeToString(deterministic=True) == msg.SerializeToString(deterministic=True)


def test_sim_time_of_own_and_foxglove_messages():
    assert codec.sim_time_ns(example("sim/state", sim_time_ns=123)) == 123
    assert codec.sim_time_ns(example("sim/tf", sim_time_ns=2_500_000_001)) == 2_500_000_001
    assert codec.sim_time_ns(example("sim/scene", sim_time_ns=7)) == 7


def test_foxglove_map_grid_holds_best_yaw_scores():
    ans = example("irm/answer")
    grid = fg.map_grid(ans)
    scores = np.frombuffer(grid.data, dtype="<f4").reshape(ans.map.ny, ans.map.nx)
    cells = np.asarray(ans.map.cells, dtype=np.float32).reshape(ans.map.ny, ans.map.nx, ans.map.nyaw)
    np.testing.assert_array_equal(scores, cells.max(axis=2))
    assert grid.column_count == ans.map.nx and grid.cell_size.x == ans.map.resolution
    assert fg.map_grid(pb.IrmAnswer()) is None


def test_foxglove_transforms_and_poses():
    state = example("sim/state")
    base, ee = fg.state_transforms(state)
    assert (base.parent_frame_id, base.child_frame_id, ee.child_frame_id) == ("world", "base_link", "ee")
    assert base.rotation.z == pytest.approx(np.sin(state.base_yaw / 2))
    plan = example("mpc/plan")
    poses = fg.plan_poses(plan)
    assert [p.position.x for p in poses.poses] == list(plan.x)
