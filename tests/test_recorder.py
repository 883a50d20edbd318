"""The recorder: what it writes, what it says it lost, and what a cut file still holds."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import can

from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import JointState, pack_log
from forcerig.rig.metrics.analysis import read_log
from forcerig.rig.recording.recorder import Recorder


def state(seq: int) -> bytes:
    return JointState(step=seq, t=seq * 1e-3, seq=seq, send_ns=1_000_000 + seq, q=[0.0] * 6,
                      dq=[0.0] * 6, tau=[0.0] * 6, cmd_step=-1, cmd_seq=-1, cmd_recv_ns=0,
                      mode="run").to_json()


def batch(seqs: range | list[int]) -> bytes:
    return pack_log([("plant/state", state(s)) for s in seqs])


LOG_KEY = schema.key(f"{schema.LOG}/plant")


def test_records_each_message_of_a_batch_stamped_by_its_sender(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.mcap")
    rec.on_zenoh(LOG_KEY, batch(range(10)))
    rec.on_can(can.Message(arbitration_id=0x1B0, data=b"\x01\x02", is_extended_id=False),
               5_000, "loopback:127.0.0.1:1")
    assert rec.state_count == 10 and rec.missing == {}
    rec.close()
    log = read_log(tmp_path / "r.mcap")
    assert [m["seq"] for m in log.get("plant/state")] == list(range(10))
    # log_time is the sender's send_ns (on the wall clock), not when it was written
    ns = log.log_ns["forcerig/plant/state"]
    assert [b - a for a, b in itertools.pairwise(ns)] == [1] * 9
    assert log.topics["can/loopback_127.0.0.1_1"][0]["data"] == [1, 2]
    assert json.loads(log.metadata["recorder"]["missing"]) == {}


def test_counts_what_never_reached_it_and_writes_it_into_the_file(tmp_path: Path) -> None:
    """A batch lost on the way (a full queue drops the oldest) is a seq gap, counted."""
    rec = Recorder(tmp_path / "r.mcap")
    rec.on_zenoh(LOG_KEY, batch(range(0, 10)))
    rec.on_zenoh(LOG_KEY, batch(range(25, 30)))  # 10..24 never came
    rec.on_zenoh(LOG_KEY, batch([30, 30, 31]))  # a duplicate is not a loss
    assert rec.missing == {"forcerig/plant/state": 15}
    rec.close()
    meta = read_log(tmp_path / "r.mcap").metadata["recorder"]
    assert json.loads(meta["missing"]) == {"forcerig/plant/state": 15}


def test_bad_batches_and_unknown_topics_are_counted_not_raised(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.mcap")
    rec.on_zenoh(LOG_KEY, batch(range(3))[:-5])  # cut short
    rec.on_zenoh("forcerig/no/such/topic", b"{}")
    rec.on_zenoh("forcerig/no/such/topic", b"{}")
    rec.close()
    rec.on_zenoh(LOG_KEY, batch(range(3, 5)))  # after close: counted, not written
    assert rec.counts["bad_log_batches"] == 1
    assert rec.counts["unknown_topic"] == 2
    assert rec.counts["after_close"] == 2


def test_a_tick_puts_the_open_chunk_on_disk(tmp_path: Path) -> None:
    """What was recorded before a tick is in the file even if the process dies then
    (the file is never finished here, as after a SIGKILL)."""
    path = tmp_path / "r.mcap"
    rec = Recorder(path, flush_period=0.0)  # every tick is due
    rec.on_zenoh(LOG_KEY, batch(range(50)))
    rec.tick()
    rec.on_zenoh(LOG_KEY, batch(range(50, 60)))  # after the last tick: may be lost
    log = read_log(path)
    assert log.damage  # unfinished, and said so
    assert [m["seq"] for m in log.get("plant/state")][:50] == list(range(50))


def test_no_tick_is_due_before_the_flush_period(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    rec = Recorder(path, flush_period=3600.0)
    rec.on_zenoh(LOG_KEY, batch(range(50)))
    rec.tick()
    assert read_log(path).get("plant/state") == []  # still in the open chunk
    rec.close()
    assert len(read_log(path).get("plant/state")) == 50


def test_the_fast_writer_writes_mcaps_file_byte_for_byte() -> None:
    """FastWriter is mcap's Writer with a cheaper add_message: the same messages, schemas,
    channels, metadata and chunking give the same bytes."""
    import io
    import random

    from mcap.writer import CompressionType, Writer

    from forcerig.rig.recording.fastmcap import FastWriter

    rng = random.Random(3)
    msgs = [(rng.randrange(3), rng.randrange(10**18), rng.randbytes(rng.randrange(0, 900)),
             rng.randrange(10**18), rng.randrange(2**32)) for _ in range(5000)]
    files = []
    for cls in (Writer, FastWriter):
        f = io.BytesIO()
        w = cls(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="forcerig")
        sid = w.register_schema("s", "jsonschema", b"{}")
        for i in range(3):
            w.register_channel(f"t{i}", "json", sid)
        for k, (ch, log_time, data, pub, seq) in enumerate(msgs):
            w.add_message(ch, log_time, data, pub, seq)
            if k == 2500:
                w.add_metadata("m", {"k": "v"})
                w.flush()  # a chunk closed early, as the recorder's tick does
        w.finish()
        files.append(f.getvalue())
    assert FastWriter(io.BytesIO()).fast  # this mcap has what it reads: the fast path ran
    assert files[0] == files[1]
