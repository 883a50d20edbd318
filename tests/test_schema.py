"""The wire schema: typed decode, JSON that any reader parses, log batches."""

from __future__ import annotations

import json

import pytest

from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import Command, JointState, pack_log, send_ns_of, unpack_log
from forcerig.errors import ProtocolError

STATE = JointState(step=3, t=0.003, seq=3, send_ns=123456789, q=[0.1] * 6, dq=[0.0] * 6,
                   tau=[1.5] * 6, cmd_step=2, cmd_seq=2, cmd_recv_ns=5, mode="run")


def test_round_trip_is_exact_and_plain_json() -> None:
    payload = STATE.to_json()
    assert JointState.from_json(payload) == STATE
    assert json.loads(payload)["q"] == [0.1] * 6  # any JSON reader gets the same values


@pytest.mark.parametrize("bad", [b'"q":"abc"', b'"step":"3"', b'"mode":7'])
def test_a_field_of_the_wrong_type_is_refused_not_passed_on(bad: bytes) -> None:
    name = bad.split(b":")[0]
    obj = json.loads(STATE.to_json())
    obj[name.strip(b'"').decode()] = json.loads(bad.split(b":", 1)[1])
    with pytest.raises(ProtocolError):
        JointState.from_json(json.dumps(obj).encode())


def test_missing_fields_and_garbage_are_protocol_errors() -> None:
    with pytest.raises(ProtocolError):
        JointState.from_json(b'{"step": 1}')
    with pytest.raises(ProtocolError):
        JointState.from_json(b"\xff not json")


def test_a_non_finite_torque_cannot_cross_the_wire_as_a_number() -> None:
    cmd = Command(step=1, seq=1, send_ns=1, tau=[float("nan")] * 6, state_seq=1,
                  state_recv_ns=0, ft_sample=-1, ft_recv_ns=0, ft_stale=True, err=[0.0] * 6,
                  status="ok", tick=1)
    assert b"null" in cmd.to_json()
    with pytest.raises(ProtocolError):
        Command.from_json(cmd.to_json())


def test_send_ns_is_read_without_decoding_the_rest() -> None:
    assert send_ns_of(STATE.to_json()) == 123456789
    assert send_ns_of(b"not json") == 0


def test_log_batches_carry_the_payloads_byte_for_byte() -> None:
    records = [("plant/state", STATE.to_json()), ("sensor/sample", b"{}"), ("x", b"")]
    assert unpack_log(pack_log(records)) == records
    with pytest.raises(ProtocolError):
        unpack_log(pack_log(records)[:-3])


def test_json_schema_is_flat_with_an_object_at_the_top() -> None:
    sc = JointState.json_schema()
    assert sc["type"] == "object" and "$ref" not in json.dumps(sc)
    assert sc["title"] == "forcerig.JointState"
    # every field but the stamps added later (optional: a sender from outside written before
    # them stays valid)
    assert set(sc["required"]) == set(sc["properties"]) - {"cmd_used_ns"}
    assert set(sc["required"]) >= {"q", "dq", "tau", "send_ns"}
    assert sc["properties"]["q"]["description"]


def test_a_topic_is_its_name_and_carries_its_type():
    """A topic constant is the name wherever a name is used, and says its message type once."""
    import pickle

    assert schema.STATE == "plant/state" and {"plant/state": 1}[schema.STATE] == 1
    assert schema.STATE.type is schema.JointState and schema.COMMAND.type is schema.Command
    assert schema.key(schema.STATE) == "forcerig/plant/state"
    ev = schema.EVENT.of("plant")
    assert ev == "event/plant" and ev.type is schema.Event
    back = pickle.loads(pickle.dumps(schema.TRUTH))
    assert back == schema.TRUTH and back.type is schema.PlantTruth
    assert type(schema.SAMPLE.name) is str  # what msgspec encodes
    # the topics table is the constants' own pairing, and every logged topic is one of them
    for name, kind in schema.TOPICS.items():
        assert name.type is kind  # type: ignore[attr-defined]
    assert schema.LOGGED <= set(schema.TOPICS)
