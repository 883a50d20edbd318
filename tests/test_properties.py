"""Property-based tests (Hypothesis): whatever arrives -- on the wire, on the CAN bus, in
a scenario file -- gives a value or the project's own error, never a crash."""

from __future__ import annotations

import math

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from forcerig.bus.links.impair import impairments_from_table
from forcerig.bus.wire import schema
from forcerig.errors import ConfigError, ProtocolError, RigError
from forcerig.rig import scenario as sm
from forcerig.sensor import protocol

MESSAGES = [schema.JointState, schema.PlantTruth, schema.Command, schema.SensorSample,
            schema.Event, schema.Stats, schema.RunControl, schema.CanFrame]
FAST = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=8) | st.dictionaries(st.text(max_size=8), inner,
                                                                 max_size=8),
    max_leaves=6)
SOME = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FAST
@given(kind=st.sampled_from(MESSAGES), payload=st.binary(max_size=300))
def test_any_bytes_decode_to_a_message_or_a_protocol_error(kind, payload: bytes) -> None:
    try:
        msg = kind.from_json(payload)
    except ProtocolError:
        return
    assert isinstance(msg, kind)


@SOME
@given(kind=st.sampled_from(MESSAGES), obj=st.dictionaries(st.text(max_size=12), json_values,
                                                           max_size=8))
def test_any_json_object_decodes_to_a_message_or_a_protocol_error(kind, obj) -> None:
    import json

    try:
        payload = json.dumps(obj).encode()
    except ValueError:
        return
    try:
        assert isinstance(kind.from_json(payload), kind)
    except ProtocolError:
        pass


@FAST
@given(batch=st.binary(max_size=400))
def test_any_log_batch_unpacks_or_is_refused(batch: bytes) -> None:
    try:
        records = schema.unpack_log(batch)
    except ProtocolError:
        return
    assert all(isinstance(t, str) and isinstance(d, bytes) for t, d in records)


frames = st.builds(
    lambda aid, data, ext, err: can.Message(arbitration_id=aid, data=data, dlc=len(data),
                                            is_extended_id=ext, is_error_frame=err),
    aid=st.sampled_from([protocol.FT_DATA_A_ID, protocol.FT_DATA_B_ID, protocol.FT_CMD_ID])
    | st.integers(0, 0x7FF),
    data=st.binary(max_size=8), ext=st.booleans(), err=st.booleans())


@FAST
@given(seq=st.lists(frames, max_size=40))
def test_the_frame_assembler_counts_and_drops_what_it_cannot_use(seq) -> None:
    asm = protocol.FrameAssembler()
    for i, msg in enumerate(seq):
        r = asm.feed(msg, i)
        if r is not None:
            assert len(r.wrench_S) == 6 and all(math.isfinite(x) for x in r.wrench_S)
    assert asm.counters["frames"] == len(seq)


@FAST
@given(counts=st.lists(st.integers(-(2 ** 15), 2 ** 15 - 1), min_size=6, max_size=6),
       status=st.integers(0, 255), sample=st.integers(0, 2 ** 16 - 1))
def test_every_sample_the_sensor_can_send_is_assembled_back(counts, status, sample) -> None:
    try:
        a, b = protocol.encode_sample(counts, status, sample)
    except (RigError, ValueError):  # a value its DBC signal cannot hold
        return
    asm = protocol.FrameAssembler()
    assert asm.feed(a, 0) is None
    r = asm.feed(b, 1)
    assert r is not None and r.counter == sample % 256  # the frames carry an 8-bit counter
    assert list(r.wrench_S) == list(protocol.counts_to_wrench(counts))


SECTIONS = [*sm.SECTIONS, "variants", "nosuch"]
tables = st.dictionaries(
    st.sampled_from(SECTIONS),
    st.dictionaries(st.sampled_from(["duration", "dt", "seed", "kind", "law", "kp", "q0",
                                     "force", "k_f", "rate_hz", "delay", "nope", "paper",
                                     "measure", "command", "clock"]), json_values, max_size=4),
    max_size=4)


@SOME
@given(data=tables)
def test_any_scenario_table_loads_or_is_refused_by_key(data) -> None:
    try:
        scen = sm.from_dict(data, "prop.toml")
    except ConfigError as exc:
        assert exc.file == "prop.toml" and exc.key is not None, exc
        return
    assert isinstance(scen, sm.Scenario)


@SOME
@given(table=st.dictionaries(st.sampled_from(["command", "state", "can", "truth", "wire"]),
                             st.dictionaries(st.text(max_size=12), json_values, max_size=4),
                             max_size=3))
def test_any_impairment_table_is_accepted_or_refused_by_key(table) -> None:
    try:
        impairments_from_table(table)
    except ConfigError as exc:
        assert exc.key
