"""The F/T CAN protocol: DBC contract, encoding, and the frame assembler's bad-traffic rules."""

from __future__ import annotations

import struct
import time

import can
import numpy as np
import pytest

from forcerig.errors import ProtocolError
from forcerig.sensor import protocol as proto

# The layout as the brief documents it, packed independently of cantools: if the DBC
# drifts from it, these tests say so.
A_STRUCT = struct.Struct("<hhhh")  # Fx, Tx, Fy, Ty
B_STRUCT = struct.Struct("<hhBB2x")  # Fz, Tz, status, counter, 2 reserved bytes


def ref_frames(counts, status: int, counter: int) -> tuple[bytes, bytes]:
    tx, ty, tz, fx, fy, fz = (int(c) for c in counts)
    return A_STRUCT.pack(fx, tx, fy, ty), B_STRUCT.pack(fz, tz, status, counter % 256)


def frame(aid: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=aid, data=data, is_extended_id=kw.pop("ext", False), **kw)


def feed_sample(asm: proto.FrameAssembler, counts, status=0, counter=0, recv_ns=0):
    a, b = proto.encode_sample(counts, status, counter)
    assert asm.feed(a, recv_ns) is None
    return asm.feed(b, recv_ns)


def bad_counters(asm: proto.FrameAssembler) -> dict[str, int]:
    return {k: v for k, v in asm.counters.items() if k not in ("frames", "samples") and v}


C0 = [100, -200, 300, 640, -64, 32]  # [Tx, Ty, Tz, Fx, Fy, Fz] counts


# ----------------------------------------------------------------------------- contract


def test_dbc_contract():
    assert (proto.FT_CMD_ID, proto.FT_DATA_A_ID, proto.FT_DATA_B_ID) == (0x1B0, 0x1B5, 0x1B6)
    assert proto.COUNTS_PER_FORCE == 64 and proto.COUNTS_PER_TORQUE == 1000
    assert proto.FORCE_SCALE == 1 / 64 and proto.TORQUE_SCALE == 0.001
    assert (proto.CMD_BIAS, proto.CMD_CLEAR_BIAS, proto.CMD_RESET_COUNTER) == (1, 2, 3)
    assert proto.COUNTER_MODULO == 256
    for msg in proto.DB.messages:
        assert msg.length == 8 and not msg.is_extended_frame and not msg.is_multiplexed()
        assert msg.comment
        for sig in msg.signals:
            assert sig.comment, sig.name
            if sig.name in proto.WRENCH_SIGNALS:
                assert sig.unit == ("N" if sig.name[0] == "F" else "N.m")


def test_encode_matches_documented_layout_on_random_counts():
    rng = np.random.default_rng(1)
    for k in range(500):
        counts = rng.integers(proto.INT16_MIN, proto.INT16_MAX + 1, 6)
        status, counter = int(rng.integers(0, 8)), int(rng.integers(0, 10_000))
        a, b = proto.encode_sample(counts, status, counter)
        ra, rb = ref_frames(counts, status, counter)
        assert (bytes(a.data), bytes(b.data)) == (ra, rb), k
        assert (a.arbitration_id, b.arbitration_id, a.dlc, b.dlc) == (0x1B5, 0x1B6, 8, 8)
        assert not a.is_extended_id and not b.is_extended_id


def test_cantools_decode_agrees_with_struct_on_random_counts():
    rng = np.random.default_rng(2)
    asm = proto.FrameAssembler()
    for k in range(500):
        counts = rng.integers(proto.INT16_MIN, proto.INT16_MAX + 1, 6)
        ra, rb = ref_frames(counts, 0, k)
        asm.feed(frame(proto.FT_DATA_A_ID, ra), 0)
        r = asm.feed(frame(proto.FT_DATA_B_ID, rb), 0)
        assert r is not None and r.counter == k % 256
        np.testing.assert_array_equal(np.rint(r.wrench_S / proto.COUNTS_SCALE), counts)
        phys = proto.DB.decode_message(proto.FT_DATA_A_ID, ra) | proto.DB.decode_message(
            proto.FT_DATA_B_ID, rb
        )
        np.testing.assert_allclose(
            [phys[n] for n in proto.WRENCH_SIGNALS], r.wrench_S, rtol=0, atol=1e-12
        )


def test_round_trip_to_quantisation():
    rng = np.random.default_rng(3)
    asm = proto.FrameAssembler()
    for k in range(300):
        w = np.concatenate([rng.uniform(-32, 32, 3), rng.uniform(-500, 500, 3)])
        counts, sat = proto.wrench_to_counts(w)
        assert not sat
        r = feed_sample(asm, counts, 0, k, recv_ns=1000 + k)
        assert r is not None and r.sample == k and r.recv_ns == 1000 + k
        assert np.all(np.abs(r.wrench_S - w) <= proto.COUNTS_SCALE / 2 + 1e-12)
        np.testing.assert_array_equal(r.wrench_S, proto.counts_to_wrench(counts))
    assert not r.wrench_S.flags.writeable


def test_wrench_to_counts_rounds_and_saturates():
    counts, sat = proto.wrench_to_counts([0.0004, -0.0006, 0, 1 / 128 + 1e-9, 0, -2.0])
    assert counts.tolist() == [0, -1, 0, 1, 0, -128] and not sat
    counts, sat = proto.wrench_to_counts([0, 0, 40.0, 600.0, -600.0, 0])
    assert counts.tolist() == [0, 0, 32767, 32767, -32768, 0] and sat
    with pytest.raises(ProtocolError):
        proto.wrench_to_counts([np.nan, 0, 0, 0, 0, 0])
    with pytest.raises(ProtocolError):
        proto.wrench_to_counts([0, 0, 0])


def test_status_bits_decode():
    asm = proto.FrameAssembler()
    flags = [
        (proto.STATUS_SATURATED, (True, False, False)),
        (proto.STATUS_FAULT, (False, True, False)),
        (proto.STATUS_TARED | proto.STATUS_SATURATED, (True, False, True)),
    ]
    for k, (status, expect) in enumerate(flags):
        r = feed_sample(asm, C0, status, k)
        assert (r.saturated, r.fault, r.tared) == expect and r.status == status


def test_encode_sample_refuses_out_of_range():
    with pytest.raises(ProtocolError):
        proto.encode_sample([40000, 0, 0, 0, 0, 0], 0, 0)
    with pytest.raises(ProtocolError):
        proto.encode_sample([0] * 5, 0, 0)
    with pytest.raises(ProtocolError):
        proto.encode_sample([0] * 6, 256, 0)
    with pytest.raises(ProtocolError):
        proto.encode_sample([0] * 6, 0, -1)


def test_counter_wraps_at_256_and_unwraps():
    asm = proto.FrameAssembler()
    samples, counters = [], []
    for k in range(250, 850):
        a, b = proto.encode_sample(C0, 0, k)  # the unwrapped index goes in, mod 256 goes out
        assert b.data[5] == k % 256
        asm.feed(a, 0)
        r = asm.feed(b, 0)
        samples.append(r.sample)
        counters.append(r.counter)
    assert samples == list(range(250, 850))
    assert counters == [k % 256 for k in range(250, 850)]
    assert bad_counters(asm) == {} and asm.counters["samples"] == 600


def test_commands_round_trip():
    for code in (proto.CMD_BIAS, proto.CMD_CLEAR_BIAS, proto.CMD_RESET_COUNTER):
        msg = proto.encode_command(code)
        assert msg.arbitration_id == 0x1B0 and msg.dlc == 8 and bytes(msg.data[1:]) == bytes(7)
        assert proto.decode_command(msg) == code
    with pytest.raises(ProtocolError):
        proto.encode_command(0x7F)
    assert proto.decode_command(frame(0x1B0, bytes([1, 0, 0]))) is None  # wrong DLC
    assert proto.decode_command(frame(0x1B0, bytes([9] + [0] * 7))) is None  # unknown code
    assert proto.decode_command(frame(0x1B0, bytes([1] + [0] * 7), ext=True)) is None
    assert proto.decode_command(proto.encode_sample(C0, 0, 0)[0]) is None


# ----------------------------------------------------------------------------- bad traffic


def test_wrong_dlc():
    asm = proto.FrameAssembler()
    assert feed_sample(asm, C0, 0, 0).sample == 0
    a, b = proto.encode_sample(C0, 0, 1)
    assert asm.feed(frame(proto.FT_DATA_A_ID, bytes(a.data[:7])), 0) is None  # short A
    assert asm.feed(b, 0) is None  # its B has no A now
    a, b = proto.encode_sample(C0, 0, 2)
    asm.feed(a, 0)
    assert asm.feed(frame(proto.FT_DATA_B_ID, bytes(b.data) + b"\0"), 0) is None  # B too long
    assert asm.feed(frame(proto.FT_DATA_B_ID, b"", is_remote_frame=True, dlc=8), 0) is None
    r = feed_sample(asm, C0, 0, 3)
    assert r is not None and r.sample == 3 and r.counter == 3
    np.testing.assert_array_equal(r.wrench_S, proto.counts_to_wrench(C0))
    assert bad_counters(asm) == {"malformed": 3, "unpaired": 1, "lost": 2}
    assert asm.counters["samples"] == 2


def test_unknown_ids_and_commands_do_not_disturb_pairing():
    asm = proto.FrameAssembler()
    a, b = proto.encode_sample(C0, 0, 7)
    asm.feed(a, 0)
    asm.feed(frame(0x123, bytes(8)), 0)
    asm.feed(frame(proto.FT_DATA_B_ID, bytes(b.data), ext=True), 0)  # 29-bit 0x1B6: another id
    asm.feed(proto.encode_command(proto.CMD_BIAS), 0)
    asm.feed(frame(proto.FT_CMD_ID, bytes(3)), 0)  # malformed command
    asm.feed(can.Message(is_error_frame=True), 0)
    r = asm.feed(b, 5)
    assert r is not None and r.sample == 7 and r.recv_ns == 5
    assert bad_counters(asm) == {"unknown_id": 2, "commands_seen": 1, "malformed": 2}
    assert feed_sample(asm, C0, 0, 8).sample == 8


def test_unpaired_frames():
    asm = proto.FrameAssembler()
    _, b0 = proto.encode_sample(C0, 0, 0)
    assert asm.feed(b0, 0) is None  # B without A
    a1, _ = proto.encode_sample([1] * 6, 0, 1)
    asm.feed(a1, 0)  # A followed by another A: this one is dropped
    r = feed_sample(asm, C0, 0, 1)
    assert r is not None and r.sample == 1
    np.testing.assert_array_equal(r.wrench_S, proto.counts_to_wrench(C0))  # the second A's values
    assert bad_counters(asm) == {"unpaired": 2}
    assert feed_sample(asm, C0, 0, 2).sample == 2


def test_counter_gap_counts_lost_and_delivers():
    asm = proto.FrameAssembler()
    assert feed_sample(asm, C0, 0, 10).sample == 10  # first sample: no complaint
    assert feed_sample(asm, C0, 0, 11).sample == 11
    assert feed_sample(asm, C0, 0, 15).sample == 15  # 12, 13, 14 lost
    assert feed_sample(asm, C0, 0, 120).sample == 120  # 104 lost
    assert feed_sample(asm, C0, 0, 230).sample == 230  # 109 lost
    assert feed_sample(asm, C0, 0, 256 + 3).sample == 259  # across the wrap: 28 lost
    assert bad_counters(asm) == {"lost": 3 + 104 + 109 + 28}
    assert feed_sample(asm, C0, 0, 260).sample == 260


def test_gap_of_half_the_counter_range_reads_as_backwards():
    asm = proto.FrameAssembler()
    feed_sample(asm, C0, 0, 0)
    assert feed_sample(asm, C0, 0, 127).sample == 127  # 126 lost: still forward
    assert feed_sample(asm, C0, 0, 127 + 128) is None  # +128: read as backwards
    assert bad_counters(asm) == {"lost": 126, "counter_jump": 1}


def test_counter_repeat_and_backwards_resynchronise():
    asm = proto.FrameAssembler()
    assert feed_sample(asm, C0, 0, 20).sample == 20
    assert feed_sample(asm, C0, 0, 20) is None  # repeat: dropped
    assert feed_sample(asm, C0, 0, 21).sample == 21
    assert feed_sample(asm, C0, 0, 3) is None  # backwards (a sensor reset): dropped, resync
    r = feed_sample(asm, C0, 0, 4)
    assert r is not None and r.sample == 22 and r.counter == 4  # sample keeps increasing
    assert bad_counters(asm) == {"counter_jump": 2}
    asm.resync()  # e.g. after sending CMD_RESET_COUNTER
    assert feed_sample(asm, C0, 0, 0).sample == 23
    assert bad_counters(asm) == {"counter_jump": 2}


def test_random_garbage_never_raises_and_good_samples_still_decode():
    rng = np.random.default_rng(4)
    asm = proto.FrameAssembler()
    ids = [proto.FT_CMD_ID, proto.FT_DATA_A_ID, proto.FT_DATA_B_ID, 0x000, 0x7FF, 0x1B7]
    for _ in range(3000):
        n = int(rng.integers(0, 9))
        msg = can.Message(
            arbitration_id=int(rng.choice(ids)),
            data=rng.integers(0, 256, n).astype(np.uint8).tobytes(),
            is_extended_id=bool(rng.random() < 0.1),
            is_remote_frame=bool(rng.random() < 0.05),
            check=False,
        )
        asm.feed(msg, 0)
    c = asm.counters
    assert c["frames"] == 3000
    asm.resync()
    r0 = feed_sample(asm, C0, 0, 100)
    r1 = feed_sample(asm, C0, 0, 101)
    assert r0 is not None and r1 is not None and r1.sample == r0.sample + 1


# ----------------------------------------------------------------------------- speed


def test_decode_time_per_sample(capsys):
    """Prints the cost of decoding (no assertion: machines differ)."""
    rng = np.random.default_rng(5)
    pairs = [proto.encode_sample(rng.integers(-30000, 30000, 6), 0, k) for k in range(2000)]
    asm = proto.FrameAssembler()
    t0 = time.perf_counter_ns()
    for a, b in pairs:
        asm.feed(a, 0)
        asm.feed(b, 0)
    per_sample = (time.perf_counter_ns() - t0) / len(pairs) / 1e3
    data = bytes(pairs[0][0].data)
    t0 = time.perf_counter_ns()
    for _ in range(5000):
        proto.DB.get_message_by_frame_id(proto.FT_DATA_A_ID).decode(data, scaling=False)
    per_frame = (time.perf_counter_ns() - t0) / 5000 / 1e3
    t0 = time.perf_counter_ns()
    for k in range(2000):
        proto.encode_sample(C0, 0, k)
    enc = (time.perf_counter_ns() - t0) / 2000 / 1e3
    assert asm.counters["samples"] == len(pairs)
    with capsys.disabled():
        print(
            f"\n[F/T decode] FrameAssembler {per_sample:.1f} us/sample (2 frames), "
            f"cantools {per_frame:.1f} us/frame, encode_sample {enc:.1f} us/sample"
        )
