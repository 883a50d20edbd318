"""A log's topic as columns reads exactly as the JSON messages did (rig.logtable)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from forcerig.bus.wire.schema import CanFrame, JointState
from forcerig.rig.metrics import logtable
from forcerig.rig.metrics.logtable import Index, Table, TableBuilder


def _state(k: int, **over: Any) -> dict[str, Any]:
    m = {"step": k, "t": k * 0.001, "seq": k, "send_ns": 10**15 + k, "q": [0.1 * k] * 6,
         "dq": [0.0] * 6, "tau": [1.5, -2.25, 0.0, 3.0, 1e-300, -0.0], "cmd_step": k - 2,
         "cmd_seq": k - 2, "cmd_recv_ns": 0, "mode": "run" if k % 7 else "hold",
         "cmd_used_ns": 0}
    m.update(over)
    return m


def _build(msgs: list[Any], kind: Any = None, expect: int = 0, raw: list[bytes] | None = None,
           keep: Any = None, tap: Any = None) -> Any:
    b = TableBuilder(kind, expect, keep, tap)
    payloads = raw if raw is not None else [json.dumps(m).encode() for m in msgs]
    for i in range(0, len(payloads), 1000):  # in pieces, as the chunks come
        b.extend(payloads[i:i + 1000])
    return b.build(), b


@pytest.mark.parametrize("kind", [None, JointState])
@pytest.mark.parametrize("expect", [0, 9000, 5000])  # no summary, a right one, a short one
def test_rows_are_the_decoded_messages_value_for_value(kind: Any, expect: int,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(logtable, "BATCH", 1500)
    msgs = [_state(k) for k in range(9000)]  # steps outgrow int16 on the way: widened
    table, _ = _build(msgs, kind, expect)
    assert isinstance(table, Table) and len(table) == len(msgs)
    assert [dict(r) for r in table] == msgs
    assert all(type(a) is type(b) for r, m in zip(table[:50], msgs[:50], strict=True)
               for a, b in zip(r.values(), m.values(), strict=True))
    assert table[-1] == msgs[-1] and dict(table[3000:3002][1]) == msgs[3001]
    assert table.column("q").shape == (9000, 6)
    assert table.column("step", np.int64).tolist() == list(range(9000))
    assert table == msgs


def test_uneven_fields_stay_lists_and_odd_topics_stay_dicts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(logtable, "BATCH", 100)
    msgs = [_state(k, q=[0.0] * (6 if k % 50 else 5), cmd_recv_ns=None if k == 7 else 0)
            for k in range(400)]
    for kind in (None, JointState):  # a null does not fit the type: read as dicts
        table, _ = _build(msgs, kind)
        assert [dict(r) for r in table] == msgs
    odd = [_state(k) for k in range(300)] + [{"step": 1}]  # fields that differ: dicts
    table, _ = _build(odd)
    assert isinstance(table, list) and table == odd
    small = [_state(k) for k in range(10)]  # events, stats: as they were
    assert _build(small)[0] == small


@pytest.mark.parametrize("kind", [None, JointState])
def test_a_projection_keeps_its_fields_value_for_value_and_no_others(kind: Any) -> None:
    """``keep``: the fields named, the same to the last digit as a whole read gives them,
    in the type's order; the others are not made (``forcerig analyse`` reads so)."""
    msgs = [_state(k) for k in range(3000)]
    keep = {"seq", "q", "mode", "cmd_recv_ns"}
    whole, _ = _build(msgs, kind)
    part, _ = _build(msgs, kind, keep=keep)
    assert isinstance(part, Table) and len(part) == len(whole) == 3000
    assert set(part.cols) == keep
    assert [dict(r) for r in part] == [{k: m[k] for k in m if k in keep} for m in msgs]
    for k in keep:
        assert np.array_equal(part.column(k), whole.column(k))
    # a topic that falls back to dicts (a null the type refuses) is cut to them too
    odd = [_state(k, cmd_recv_ns=None if k == 7 else 0) for k in range(600)]
    got, _ = _build(odd, kind, keep=keep)
    assert [dict(r) for r in got] == [{k: m[k] for k in m if k in keep} for m in odd]
    counted, _ = _build(msgs, kind, keep=())  # named with no field: only counted
    assert len(counted) == 3000 and not counted.cols


@pytest.mark.parametrize("kind", [None, JointState])
@pytest.mark.parametrize("expect", [0, 3000])
def test_a_tap_gets_every_batch_of_its_fields_and_the_table_keeps_its_own(
        kind: Any, expect: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """A fold reads fields through the tap (rig.metrics.canfold): each batch's columns of
    the kept and the tapped fields, in order; the table keeps only its own. A topic that
    falls back to dicts is tapped the same (a field a message lacks: None)."""
    monkeypatch.setattr(logtable, "BATCH", 700)
    for msgs in ([_state(k) for k in range(3000)],
                 [_state(k, cmd_recv_ns=None if k == 7 else 0) for k in range(3000)]):
        got: dict[str, list[Any]] = {}
        sizes: list[int] = []

        def take(cols: dict[str, Any], n: int, got: dict[str, list[Any]] = got,
                 sizes: list[int] = sizes) -> None:
            sizes.append(n)
            for k, v in cols.items():
                assert len(v) == n
                got.setdefault(k, []).extend(v.tolist() if isinstance(v, np.ndarray) else v)

        table, _ = _build(msgs, kind, expect, keep={"seq", "mode"}, tap=({"q", "mode"}, take))
        assert set(table.cols) == {"seq", "mode"}
        assert [dict(r) for r in table] == [{"seq": m["seq"], "mode": m["mode"]} for m in msgs]
        assert sum(sizes) == 3000 and set(got) == {"seq", "mode", "q"}
        for k in got:
            assert got[k] == [m[k] for m in msgs], k


def test_an_unreadable_message_is_left_out_with_its_place_known() -> None:
    raw = [json.dumps(_state(k)).encode() for k in range(600)]
    raw[250] = b"{not json"
    table, builder = _build([], raw=raw)
    assert len(table) == 599 and builder.dropped == [250]
    assert 250 not in builder.kept and len(builder.kept) == 599
    assert table[250]["step"] == 251


def test_can_frames_keep_their_bytes_in_one_byte_each() -> None:
    frames = [CanFrame(recv_ns=k, arbitration_id=0x1B5, is_extended_id=False, dlc=8,
                       data=[k % 256, 255, 0, 1, 2, 3, 4, 5], channel="loopback",
                       send_ns=k).to_json() for k in range(1000)]
    table, _ = _build([], CanFrame, 1000, raw=frames)
    assert table.cols["data"].dtype == np.uint8
    assert table[300]["data"] == [44, 255, 0, 1, 2, 3, 4, 5]
    assert [json.loads(f) for f in frames] == [dict(r) for r in table]


def test_an_index_finds_the_last_message_of_a_key_as_a_dict_would() -> None:
    keys = np.array([5, 3, 5, 9, 3, 3])
    idx = Index(keys)
    found, at = idx.find(np.array([3, 4, 5, 9, -1]))
    as_dict = {k: i for i, k in enumerate(keys.tolist())}
    assert found.tolist() == [True, False, True, True, False]
    assert at[found].tolist() == [as_dict[3], as_dict[5], as_dict[9]]
    assert idx.in_dict_order().tolist() == list(as_dict.values())
    assert Index(np.array([], dtype=int)).find(np.array([1]))[0].tolist() == [False]
    # keys in increasing order (a topic's seqs, as a rule) are found without a sort
    ordered = np.array([2, 4, 7, 8], dtype=np.int32)
    idx = Index(ordered)
    found, at = idx.find(np.array([7, 3, 2, 9, 8]))
    assert found.tolist() == [True, False, True, False, True]
    assert at.tolist() == [2, 0, 0, 0, 3] and idx.in_dict_order().tolist() == [0, 1, 2, 3]
