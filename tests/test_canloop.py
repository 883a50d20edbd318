"""The loopback CAN hub and bus, and the CAN spec rules (no SocketCAN needed)."""

from __future__ import annotations

import copy
import socket
import struct
import threading
import time

import can
import numpy as np
import pytest

import forcerig.bus.can.canbus as canbus
from forcerig.bus.can.canbus import open_can, resolve_can_spec, vcan_available
from forcerig.bus.can.canloop import (
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    RECORD,
    RECORD_FD,
    WIRE_VERSION,
    CanHub,
    LoopbackBus,
    LoopbackBusError,
    pack_frame,
    unpack_frame,
)
from forcerig.errors import BusError, ConfigError


class Recorder:
    """on_frame callback collecting (msg, recv_ns) from the hub thread."""

    def __init__(self) -> None:
        self.frames: list[tuple[can.Message, int]] = []
        self.lock = threading.Lock()

    def __call__(self, msg: can.Message, recv_ns: int) -> None:
        with self.lock:
            self.frames.append((msg, recv_ns))

    def wait_for(self, n: int, timeout: float = 10.0) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.frames) >= n:
                    return len(self.frames)
            time.sleep(0.005)
        return len(self.frames)


@pytest.fixture
def recorder() -> Recorder:
    return Recorder()


@pytest.fixture
def hub(recorder):
    h = CanHub(on_frame=recorder)
    yield h
    h.close()


@pytest.fixture
def clients(hub):
    buses = [LoopbackBus(hub.address) for _ in range(3)]
    assert hub.wait_for_clients(3)
    yield buses
    for b in buses:
        b.shutdown()


def msg(i: int, aid: int = 0x1B5, **kw) -> can.Message:
    return can.Message(
        arbitration_id=aid, data=struct.pack("<II", i, ~i & 0xFFFFFFFF), is_extended_id=False, **kw
    )


def wait_until(pred, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def test_relayed_to_others_not_to_sender(hub, clients, recorder):
    a, b, c = clients
    assert hub.address.startswith("127.0.0.1:")
    a.send(msg(1))
    for rx in (b, c):
        got = rx.recv(2.0)
        assert (
            got is not None
            and got.arbitration_id == 0x1B5
            and bytes(got.data) == bytes(msg(1).data)
        )
        assert got.dlc == 8 and not got.is_extended_id and got.channel == hub.address
    assert a.recv(0.2) is None
    assert recorder.wait_for(1) == 1
    seen, recv_ns = recorder.frames[0]
    assert bytes(seen.data) == bytes(msg(1).data) and recv_ns > 0


def test_frame_kinds_survive(hub, clients):
    a, b, _ = clients
    sent = [
        can.Message(arbitration_id=0x1ABCDEF0 & 0x1FFFFFFF, data=b"\x01", is_extended_id=True),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x1B5, is_remote_frame=True, dlc=8, is_extended_id=False),
    ]
    for m in sent:
        a.send(m)
    for m in sent:
        got = b.recv(2.0)
        assert got is not None
        assert (got.arbitration_id, got.is_extended_id, got.is_remote_frame, got.dlc) == (
            m.arbitration_id,
            m.is_extended_id,
            m.is_remote_frame,
            m.dlc,
        )
        assert bytes(got.data) == bytes(m.data)


def test_order_preserved_for_10k_frames(hub, clients, recorder):
    a, b, c = clients
    n = 10_000
    for i in range(n):
        a.send(msg(i))
    for rx in (b, c):
        ids = []
        for _ in range(n):
            got = rx.recv(5.0)
            assert got is not None
            ids.append(struct.unpack("<I", bytes(got.data[:4]))[0])
        assert ids == list(range(n))
    assert recorder.wait_for(n) == n
    assert [struct.unpack("<I", bytes(m.data[:4]))[0] for m, _ in recorder.frames] == list(range(n))
    assert hub.stats["frames"] == n and hub.stats["dropped"] == 0


def test_two_senders_interleave_and_callback_sees_all(hub, clients, recorder):
    a, b, c = clients
    for i in range(100):
        a.send(msg(i, aid=0x100))
        b.send(msg(i, aid=0x200))
    got = [c.recv(2.0) for _ in range(200)]
    for aid in (0x100, 0x200):  # per-sender order is kept
        seq = [struct.unpack("<I", bytes(m.data[:4]))[0] for m in got if m.arbitration_id == aid]
        assert seq == list(range(100))
    assert len([a.recv(1.0) for _ in range(100)]) == 100  # a gets b's frames only
    assert a.recv(0.1) is None
    assert recorder.wait_for(200) == 200


def test_a_client_disconnecting_does_not_break_the_hub(hub, clients):
    a, b, c = clients
    c.shutdown()
    assert wait_until(lambda: hub.n_clients == 2)
    a.send(msg(5))
    assert b.recv(2.0) is not None
    # an abrupt peer: half a record, then gone
    raw = socket.create_connection(("127.0.0.1", hub.port))
    assert hub.wait_for_clients(3)
    raw.sendall(b"\x00" * 10)
    raw.close()
    assert wait_until(lambda: hub.n_clients == 2)
    # a peer that breaks the protocol is disconnected, the others carry on
    raw = socket.create_connection(("127.0.0.1", hub.port))
    assert hub.wait_for_clients(3)
    raw.sendall(RECORD.pack(0, 0x123, 9, 0, WIRE_VERSION, 0, bytes(8)))  # dlc 9
    assert wait_until(lambda: hub.stats["bad_records"] == 1 and hub.n_clients == 2)
    raw.close()
    # a client of the 24-byte version-1 format (zero padding where the version now is)
    raw = socket.create_connection(("127.0.0.1", hub.port))
    assert hub.wait_for_clients(3)
    raw.sendall(struct.pack("<QIBB2x8s", 0, 0x123, 8, 0, bytes(8)))
    assert wait_until(lambda: hub.stats["bad_records"] == 2 and hub.n_clients == 2)
    raw.close()
    d = LoopbackBus(hub.address)
    try:
        assert hub.wait_for_clients(3)
        a.send(msg(6))
        for rx in (b, d):
            got = rx.recv(2.0)
            assert got is not None and struct.unpack("<I", bytes(got.data[:4]))[0] == 6
    finally:
        d.shutdown()


def test_hub_close_ends_clients_with_an_error():
    h = CanHub()
    b = LoopbackBus(h.address)
    assert h.wait_for_clients(1)
    h.close()
    h.close()  # idempotent
    with pytest.raises(LoopbackBusError):
        b.recv(2.0)
    b.shutdown()
    b.shutdown()  # idempotent


def test_shutdown_wakes_a_blocked_recv(hub):
    b = LoopbackBus(hub.address)
    errors: list[BaseException] = []

    def reader() -> None:
        try:
            b.recv(None)
        except BaseException as exc:
            errors.append(exc)

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    time.sleep(0.05)
    b.shutdown()
    t.join(5.0)
    assert not t.is_alive() and len(errors) == 1 and isinstance(errors[0], BusError)


def test_no_truncation_and_loopback_only(hub):
    b = LoopbackBus(hub.address)
    try:
        fd = can.Message(arbitration_id=0x1B5, data=bytes(12), is_fd=True, is_extended_id=False)
        with pytest.raises(LoopbackBusError, match="fd=True") as info:
            b.send(fd)  # a classic bus (as SocketCAN without fd=True)
        assert isinstance(info.value, BusError) and isinstance(info.value, can.CanError)
        with pytest.raises(LoopbackBusError, match="at most 8"):
            b.send(can.Message(arbitration_id=0x1B5, data=bytes(9), is_extended_id=False))
    finally:
        b.shutdown()
    with pytest.raises(LoopbackBusError, match="at most 64"):
        pack_frame(can.Message(arbitration_id=1, data=bytes(65), is_fd=True))
    with pytest.raises(LoopbackBusError, match="remote"):
        pack_frame(can.Message(arbitration_id=1, is_remote_frame=True, is_fd=True))
    with pytest.raises(LoopbackBusError, match="out of range"):
        pack_frame(can.Message(arbitration_id=0x800, is_extended_id=False))
    with pytest.raises(BusError, match=r"127\.0\.0\.0/8"):
        LoopbackBus("10.1.2.3:4567")
    with pytest.raises(BusError):
        LoopbackBus("localhost")
    with pytest.raises(BusError, match="cannot connect"):
        LoopbackBus("127.0.0.1:1", connect_timeout=1.0)


def test_python_can_entry_point(hub):
    a = can.Bus(interface="forcerig_loopback", channel=hub.address)
    b = can.Bus(interface="forcerig_loopback", channel=hub.address)
    try:
        assert isinstance(a, LoopbackBus)
        assert hub.wait_for_clients(2)
        a.send(msg(9))
        assert b.recv(2.0) is not None
    finally:
        a.shutdown()
        b.shutdown()


def test_round_trip_latency(hub, capsys):
    """Ping-pong through the hub; prints median / p99 (no assertion: machines differ)."""
    a = LoopbackBus(hub.address)
    b = LoopbackBus(hub.address)
    try:
        assert hub.wait_for_clients(2)
        rtt = []
        for i in range(1000):
            t0 = time.perf_counter_ns()
            a.send(msg(i))
            got = b.recv(2.0)
            b.send(got)
            back = a.recv(2.0)
            rtt.append(time.perf_counter_ns() - t0)
            assert back is not None
        us = np.array(rtt) / 1e3
        with capsys.disabled():
            print(
                f"\n[CanHub] round trip a->hub->b->hub->a (1 process): "
                f"median {np.median(us):.0f} us, "
                f"p99 {np.percentile(us, 99):.0f} us, max {us.max():.0f} us"
            )
    finally:
        a.shutdown()
        b.shutdown()


# ----------------------------------------------------------------------------- specs


def test_vcan_available_never_raises():
    assert vcan_available("vcan0") in (True, False)
    assert vcan_available("../../etc") is False
    assert vcan_available("") is False
    assert vcan_available("no_such_if0") is False


def test_resolve_auto(monkeypatch):
    monkeypatch.setattr(canbus, "vcan_available", lambda name="vcan0": False)
    assert resolve_can_spec("auto", "127.0.0.1:4000") == "loopback:127.0.0.1:4000"
    with pytest.raises(ConfigError, match="vcan0"):
        resolve_can_spec("auto", None)
    monkeypatch.setattr(canbus, "vcan_available", lambda name="vcan0": True)
    assert resolve_can_spec("auto", "127.0.0.1:4000") == "socketcan:vcan0"
    assert resolve_can_spec("auto", None) == "socketcan:vcan0"


@pytest.mark.parametrize(
    ("spec", "hub", "expect"),
    [
        ("socketcan:vcan0", None, "socketcan:vcan0"),
        ("socketcan:can1", "127.0.0.1:5", "socketcan:can1"),
        ("loopback:127.0.0.1:4000", None, "loopback:127.0.0.1:4000"),
        ("loopback", "127.0.0.1:4001", "loopback:127.0.0.1:4001"),
        ("virtual:x", None, "virtual:x"),
        (" virtual:rig ", None, "virtual:rig"),
    ],
)
def test_resolve_explicit(spec, hub, expect):
    assert resolve_can_spec(spec, hub) == expect


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "can0",
        "vcan0",
        "socketcan:",
        "socketcan:a/b",
        "socketcan:averyveryverylongname",
        "loopback:10.0.0.1:4000",
        "loopback:127.0.0.1:0",
        "loopback:127.0.0.1:x",
        "loopback:127.0.0.1",
        "loopback",
        "virtual:",
        "udp_multicast:239.0.0.1",
        "auto:vcan0",
    ],
)
def test_resolve_rejects_with_the_allowed_forms(spec):
    with pytest.raises(ConfigError, match="allowed: 'auto', 'socketcan:IFACE'"):
        resolve_can_spec(spec, None)


def test_auto_refuses_a_non_loopback_hub(monkeypatch):
    monkeypatch.setattr(canbus, "vcan_available", lambda name="vcan0": False)
    with pytest.raises(ConfigError, match="loopback"):
        resolve_can_spec("auto", "192.168.1.2:4000")


def test_open_can_virtual():
    a = open_can("virtual:forcerig_test")
    b = open_can(resolve_can_spec("virtual:forcerig_test", None))
    try:
        a.send(msg(3))
        got = b.recv(1.0)
        assert got is not None and bytes(got.data) == bytes(msg(3).data)
    finally:
        a.shutdown()
        b.shutdown()


def test_open_can_loopback_and_failures(hub):
    bus_ = open_can(resolve_can_spec("loopback", hub.address))
    try:
        assert isinstance(bus_, LoopbackBus)
    finally:
        bus_.shutdown()
    with pytest.raises(BusError, match=r"loopback:127\.0\.0\.1:1"):
        open_can("loopback:127.0.0.1:1")
    with pytest.raises(BusError, match="bogus"):
        open_can("bogus")
    if not vcan_available("vcan0"):
        with pytest.raises(BusError, match="socketcan:vcan0"):
            open_can("socketcan:vcan0")


# ----------------------------------------------------------------------------- records


@pytest.mark.parametrize(
    "m",
    [
        can.Message(arbitration_id=0x1B5, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01", is_extended_id=True),
        can.Message(arbitration_id=0x200, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0, is_error_frame=True, data=bytes(8)),
        can.Message(arbitration_id=0x123, is_fd=True, data=bytes(range(64)), is_extended_id=False),
        can.Message(arbitration_id=0x98765, is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, data=b"\xff" * 48),
        can.Message(arbitration_id=0x7, is_fd=True, data=b"\x05" * 8, is_extended_id=False),
    ],
    ids=["std", "ext", "remote", "error", "fd64", "fd48-brs-esi", "fd8"],
)
def test_record_round_trip(m):
    rec = pack_frame(m, timestamp_ns=1_700_000_000_123_456_789)
    assert len(rec) == (RECORD_FD.size if m.is_fd else RECORD.size)
    assert rec[14] == WIRE_VERSION
    got = unpack_frame(rec, channel="127.0.0.1:1")
    for attr in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
                 "is_fd", "bitrate_switch", "error_state_indicator", "dlc"):
        assert getattr(got, attr) == getattr(m, attr), attr
    assert bytes(got.data) == bytes(m.data) and got.is_rx and got.channel == "127.0.0.1:1"
    # float seconds: within the resolution of a float64 at 1.7e9 s (2**-22 s ~ 0.24 us)
    assert abs(got.timestamp * 1e9 - 1_700_000_000_123_456_789) < 300
    echoed = unpack_frame(pack_frame(m, echo=True))
    assert not echoed.is_rx


def test_fd_payloads_are_padded_to_an_fd_length():
    for n, padded in ((9, 12), (13, 16), (21, 24), (25, 32), (33, 48), (49, 64), (64, 64)):
        got = unpack_frame(pack_frame(can.Message(arbitration_id=1, is_fd=True,
                                                  data=b"\x11" * n)))
        assert got.dlc == padded and bytes(got.data) == b"\x11" * n + bytes(padded - n)


@pytest.mark.parametrize(
    ("length", "flags", "version", "reserved", "size"),
    [
        (9, 0x00, WIRE_VERSION, 0, 24),  # classic with 9 bytes
        (8, 0x10, WIRE_VERSION, 0, 24),  # BRS without FD
        (10, 0x08, WIRE_VERSION, 0, 80),  # not an FD length
        (8, 0x0A, WIRE_VERSION, 0, 80),  # remote FD frame
        (8, 0x80, WIRE_VERSION, 0, 24),  # unknown flag
        (8, 0x00, 1, 0, 24),  # another version
        (8, 0x00, WIRE_VERSION, 1, 24),  # reserved byte set
    ],
)
def test_malformed_records_are_refused(length, flags, version, reserved, size):
    layout = RECORD if size == 24 else RECORD_FD
    with pytest.raises(ValueError, match="malformed"):
        unpack_frame(layout.pack(0, 0x10, length, flags, version, reserved, b""))


def test_a_malformed_fd_record_disconnects_its_sender(hub, clients):
    a, b, _ = clients
    raw = socket.create_connection(("127.0.0.1", hub.port))
    assert hub.wait_for_clients(4)
    good = pack_frame(can.Message(arbitration_id=0x10, is_fd=True, data=bytes(64)))
    raw.sendall(good + RECORD_FD.pack(0, 0x10, 10, 0x08, WIRE_VERSION, 0, b""))
    assert wait_until(lambda: hub.stats["bad_records"] == 1 and hub.n_clients == 3)
    raw.close()
    # the good record before it was relayed (counted once flushed: wait for that too)
    assert wait_until(lambda: hub.stats["frames"] == 1), hub.stats
    a.send(msg(1))
    got = b.recv(2.0)  # b was opened without fd=True: it skipped the FD frame
    assert got is not None and not got.is_fd and b.fd_frames_skipped == 1


def test_records_split_across_reads_are_reassembled(hub, recorder):
    """A record cut between TCP segments (a header alone, an FD record in 3 pieces)."""
    b = LoopbackBus(hub.address, fd=True)
    raw = socket.create_connection(("127.0.0.1", hub.port))
    raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    try:
        assert hub.wait_for_clients(2)
        fd = pack_frame(can.Message(arbitration_id=0x55, is_fd=True, data=bytes(range(64))))
        classic = pack_frame(msg(7))
        stream = fd + classic
        for piece in (stream[:10], stream[10:16], stream[16:50], stream[50:90], stream[90:]):
            raw.sendall(piece)
            time.sleep(0.02)
        first, second = b.recv(2.0), b.recv(2.0)
        assert first is not None and first.is_fd and bytes(first.data) == bytes(range(64))
        assert second is not None and bytes(second.data) == bytes(msg(7).data)
        assert recorder.wait_for(2) == 2 and hub.stats["bad_records"] == 0
    finally:
        raw.close()
        b.shutdown()


# ----------------------------------------------------------------------------- back to back


class Back2BackTest:
    """Buses on one CAN, tested against each other, in the style of python-can's
    test/back2back_test.py: one suite, re-run per backend by the class attributes.

    python-can's ``virtual`` bus is the reference (it too stamps a frame at send and gives
    its own frames is_rx=False); the loopback hub must behave the same.
    """

    INTERFACE = "virtual"
    TIMEOUT = 2.0

    @pytest.fixture(autouse=True)
    def _bus_channel(self, request):
        self.channel = f"forcerig_b2b_{request.node.name}"
        self.hub: CanHub | None = None
        self.buses: list[can.BusABC] = []
        yield
        for bus_ in self.buses:
            bus_.shutdown()

    def open(self, **kw) -> can.BusABC:
        """One more bus on the test's CAN (connected before this returns)."""
        bus_ = can.Bus(interface=self.INTERFACE, channel=self.channel, fd=True,
                       bitrate=500_000, single_handle=True, **kw)
        self.buses.append(bus_)
        if self.hub is not None:
            assert self.hub.wait_for_clients(len(self.buses))
        return bus_

    def check_received(self, got: can.Message | None, sent: can.Message) -> None:
        assert got is not None, f"no message received on {self.INTERFACE}"
        for attr in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
                     "is_fd", "bitrate_switch", "error_state_indicator", "dlc"):
            assert getattr(got, attr) == getattr(sent, attr), attr
        if not sent.is_remote_frame:
            assert bytes(got.data) == bytes(sent.data)
        assert got.channel == self.channel

    def send_and_receive(self, m: can.Message) -> None:
        bus1, bus2 = self.open(), self.open()
        bus1.send(m)
        got = bus2.recv(self.TIMEOUT)
        self.check_received(got, m)
        assert got.is_rx
        m2 = copy.deepcopy(m)
        m2.arbitration_id += 1  # the other way, another frame
        bus2.send(m2)
        self.check_received(bus1.recv(self.TIMEOUT), m2)
        assert bus1.recv(0.05) is None and bus2.recv(0.05) is None  # no own frames

    def test_no_message(self):
        assert self.open().recv(0.1) is None

    def test_standard_message(self):
        self.send_and_receive(can.Message(is_extended_id=False, arbitration_id=0x100,
                                          data=[1, 2, 3, 4, 5, 6, 7, 8]))

    def test_extended_message(self):
        self.send_and_receive(can.Message(is_extended_id=True, arbitration_id=0x123456,
                                          data=[10, 11, 12, 13, 14, 15, 16, 17]))

    def test_remote_message(self):
        self.send_and_receive(can.Message(is_extended_id=False, arbitration_id=0x200,
                                          is_remote_frame=True, dlc=4))

    def test_remote_extended_message(self):
        self.send_and_receive(can.Message(is_extended_id=True, arbitration_id=0x1FFFFFFE,
                                          is_remote_frame=True, dlc=0))

    def test_dlc_less_than_eight(self):
        self.send_and_receive(can.Message(is_extended_id=False, arbitration_id=0x300,
                                          data=[4, 5, 6]))

    def test_empty_message(self):
        self.send_and_receive(can.Message(is_extended_id=False, arbitration_id=0x7FE))

    def test_fd_message(self):
        self.send_and_receive(can.Message(is_fd=True, is_extended_id=True,
                                          arbitration_id=0x56789, data=[0xFF] * 64))

    def test_fd_message_with_brs(self):
        self.send_and_receive(can.Message(is_fd=True, bitrate_switch=True, is_extended_id=True,
                                          arbitration_id=0x98765, data=[0xFF] * 48))

    def test_fd_message_with_brs_esi_64_bytes_std_id(self):
        self.send_and_receive(can.Message(is_fd=True, bitrate_switch=True,
                                          error_state_indicator=True, is_extended_id=False,
                                          arbitration_id=0x7F0, data=bytes(range(64))))

    def test_fd_message_of_every_fd_length(self):
        bus1, bus2 = self.open(), self.open()
        sent = [can.Message(is_fd=True, is_extended_id=False, arbitration_id=0x10 + n,
                            data=bytes(range(n)))
                for n in (0, 1, 5, 8, 12, 16, 20, 24, 32, 48, 64)]
        for m in sent:
            bus1.send(m)
        for m in sent:
            self.check_received(bus2.recv(self.TIMEOUT), m)

    def test_timestamp_is_the_senders(self):
        """The frame keeps the time it was sent at, however late it is read."""
        bus1, bus2, bus3 = self.open(), self.open(), self.open(receive_own_messages=True)
        t0 = time.time()
        bus3.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"t",
                              timestamp=12.5))  # a sender's own stamp is not kept
        t1 = time.time()
        time.sleep(0.3)  # the receivers read 0.3 s later
        got = [bus_.recv(self.TIMEOUT) for bus_ in (bus1, bus2, bus3)]
        read_at = time.time()
        assert all(g is not None for g in got)
        ts = {g.timestamp for g in got}
        assert len(ts) == 1, f"receivers and the sender's echo differ: {ts}"
        (stamp,) = ts
        assert t0 - 1e-6 <= stamp <= t1 + 1e-6 and read_at - stamp > 0.25

    def test_timestamps_step_with_the_sender(self):
        bus1, bus2 = self.open(), self.open()
        bus2.send(can.Message(arbitration_id=1, is_extended_id=False))
        time.sleep(0.2)
        bus2.send(can.Message(arbitration_id=2, is_extended_id=False))
        first, second = bus1.recv(self.TIMEOUT), bus1.recv(self.TIMEOUT)
        assert first is not None and second is not None
        assert 0.18 <= second.timestamp - first.timestamp <= 1.0

    def test_message_direction(self):
        """Others' frames come with is_rx=True, a bus's own echo with is_rx=False."""
        bus1, bus2 = self.open(), self.open()
        bus3 = self.open(receive_own_messages=True)
        m = can.Message(is_extended_id=False, arbitration_id=0x300, data=[2, 1, 3])
        bus3.send(m)
        got1, got2, own = (bus_.recv(self.TIMEOUT) for bus_ in (bus1, bus2, bus3))
        for g in (got1, got2, own):
            self.check_received(g, m)
        assert got1.is_rx and got2.is_rx and not own.is_rx
        assert got1 is not got2 and got1 is not own
        bus1.send(m)  # an own-message bus gets the others' frames as is_rx=True
        from_1 = bus3.recv(self.TIMEOUT)
        self.check_received(from_1, m)
        assert from_1.is_rx and bus3.recv(0.05) is None

    def test_a_sender_does_not_get_its_own_frame_by_default(self):
        bus1, bus2, bus3 = self.open(), self.open(), self.open()
        bus1.send(msg(1))
        assert bus2.recv(self.TIMEOUT) is not None and bus3.recv(self.TIMEOUT) is not None
        assert bus1.recv(0.2) is None

    def test_three_buses_see_one_order(self):
        """Every bus sees the frames of all senders (its own ones too, when asked) in one
        order, each sender's in the order it sent them."""
        buses = [self.open(receive_own_messages=True) for _ in range(3)]
        n = 300
        for i in range(n):
            for k, bus_ in enumerate(buses):
                bus_.send(msg(i, aid=0x100 * (k + 1)))
        seen = []
        for bus_ in buses:
            got = [bus_.recv(self.TIMEOUT) for _ in range(3 * n)]
            assert all(g is not None for g in got)
            seq = [(g.arbitration_id, struct.unpack("<I", bytes(g.data[:4]))[0]) for g in got]
            for k in range(3):
                aid = 0x100 * (k + 1)
                assert [i for a, i in seq if a == aid] == list(range(n))
            assert sum(not g.is_rx for g in got) == n  # its own n frames, marked as sent
            assert bus_.recv(0.05) is None
            seen.append(seq)
        assert seen[0] == seen[1] == seen[2]


class TestBack2BackVirtual(Back2BackTest):
    """The reference: python-can's in-process virtual bus."""


class TestBack2BackLoopback(Back2BackTest):
    """The rig's hub, through python-can's entry point, exactly as a python-can user opens it."""

    INTERFACE = "forcerig_loopback"

    @pytest.fixture(autouse=True)
    def _bus_channel(self):
        self.hub = CanHub()
        self.channel = self.hub.address
        self.buses = []
        yield
        for bus_ in self.buses:
            bus_.shutdown()
        self.hub.close()

    def test_fd_frames_need_fd_true(self):
        """As a SocketCAN socket without CAN_RAW_FD_FRAMES: an FD frame is refused on send
        and skipped (counted) on receive; classic frames pass."""
        fd_bus = self.open()
        classic = can.Bus(interface=self.INTERFACE, channel=self.channel)
        self.buses.append(classic)
        assert self.hub.wait_for_clients(2)
        assert classic.protocol == can.CanProtocol.CAN_20
        assert fd_bus.protocol == can.CanProtocol.CAN_FD
        fd_bus.send(can.Message(is_fd=True, arbitration_id=1, data=bytes(64)))
        fd_bus.send(msg(2))
        got = classic.recv(self.TIMEOUT)
        assert got is not None and bytes(got.data) == bytes(msg(2).data)
        assert classic.fd_frames_skipped == 1
        with pytest.raises(can.CanError, match="fd=True"):
            classic.send(can.Message(is_fd=True, arbitration_id=1, data=bytes(8)))

    def test_received_timestamp_is_the_records(self):
        """Exactly the record's sender stamp, to the float's resolution."""
        bus1 = self.open()
        raw = socket.create_connection(("127.0.0.1", self.hub.port))
        try:
            assert self.hub.wait_for_clients(2)
            stamps = [1_700_000_000_000_000_001, 1_700_000_000_999_999_999, 1]
            for ts in stamps:
                raw.sendall(pack_frame(msg(0), timestamp_ns=ts))
            for ts in stamps:
                got = bus1.recv(self.TIMEOUT)
                assert got is not None and got.timestamp == ts / 1e9
                assert abs(got.timestamp * 1e9 - ts) < 300
        finally:
            raw.close()


def test_drain_frames_reads_the_hubs_records_as_python_can_would() -> None:
    """CanInput.drain_frames (the controller's bulk read) gives what drain's can.Messages
    say, field for field, on the loopback hub (straight from its records) and on
    python-can's virtual bus (through python-can)."""
    assert (canbus._F_EXT, canbus._F_RTR, canbus._F_ERR, canbus._F_FD) == (
        FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR, FLAG_FD)
    frames = [can.Message(arbitration_id=0x1B5, data=bytes(range(8)), is_extended_id=False),
              can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True),
              can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=3,
                          is_extended_id=False)]
    with CanHub() as hub:
        tx, a, b = (LoopbackBus(hub.address) for _ in range(3))
        try:
            assert hub.wait_for_clients(3)
            for m in frames:
                tx.send(m)
            got_a: list = []
            got_b: list = []
            deadline = time.monotonic() + 5
            while (len(got_a) < 3 or len(got_b) < 3) and time.monotonic() < deadline:
                got_a += canbus.CanInput(a).drain_frames() if len(got_a) < 3 else []
                got_b += canbus.CanInput(b).drain() if len(got_b) < 3 else []
                time.sleep(0.01)
            assert len(got_a) == len(got_b) == 3
            for (f, _), (m, _) in zip(got_a, got_b, strict=True):
                assert (f.arbitration_id, f.is_extended_id, f.is_remote_frame, f.is_error_frame,
                        f.dlc, f.data, f.is_fd) == (
                    m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame,
                    m.dlc, bytes(m.data or b""), m.is_fd)
                assert abs(f.timestamp - m.timestamp) < 1e-6
        finally:
            for bus in (tx, a, b):
                bus.shutdown()
    v1, v2 = (can.Bus(interface="virtual", channel="drain-frames") for _ in range(2))
    try:
        v1.send(frames[0])
        deadline = time.monotonic() + 5
        got: list = []
        while not got and time.monotonic() < deadline:
            got = canbus.CanInput(v2).drain_frames()
        assert got and got[0][0].data == frames[0].data and got[0][0].arbitration_id == 0x1B5
    finally:
        v1.shutdown()
        v2.shutdown()


class TestBack2BackLoopbackDirect(TestBack2BackLoopback):
    """The same suite on direct buses (what the rig's nodes open): each sends its frames
    to the others itself, and the hub only keeps the members' list."""

    def open(self, **kw) -> can.BusABC:
        return super().open(direct=True, **kw)

    def test_three_buses_see_one_order(self):
        """Direct mode keeps each sender's order at every reader, not one order across
        senders (no relay puts them in a line): every frame arrives, each sender's in turn."""
        buses = [self.open(receive_own_messages=True) for _ in range(3)]
        n = 300
        for i in range(n):
            for k, bus_ in enumerate(buses):
                bus_.send(msg(i, aid=0x100 * (k + 1)))
        for bus_ in buses:
            got = [bus_.recv(self.TIMEOUT) for _ in range(3 * n)]
            assert all(g is not None for g in got)
            seq = [(g.arbitration_id, struct.unpack("<I", bytes(g.data[:4]))[0]) for g in got]
            for k in range(3):
                assert [i for a, i in seq if a == 0x100 * (k + 1)] == list(range(n))
            assert sum(not g.is_rx for g in got) == n
            assert bus_.recv(0.05) is None


def test_direct_and_relayed_buses_share_one_bus(hub, recorder):
    """A direct bus reaches a relayed one (and the hub's callback) and back; the relay is
    there only while someone needs it: with direct buses alone the hub reads no frame."""
    a, b = LoopbackBus(hub.address, direct=True), LoopbackBus(hub.address, direct=True)
    try:
        a.send(msg(1))
        assert b.recv(2.0).data == msg(1).data
        assert recorder.wait_for(1) == 1  # the hub's callback makes it a member
        plain = LoopbackBus(hub.address)
        assert hub.wait_for_clients(3)
        a.send_many([msg(2), msg(3)])
        assert [struct.unpack("<I", bytes(plain.recv(2.0).data[:4]))[0]
                for _ in range(2)] == [2, 3]
        assert [struct.unpack("<I", bytes(b.recv(2.0).data[:4]))[0]
                for _ in range(2)] == [2, 3]
        plain.send(msg(4, aid=0x1B0))
        for bus_ in (a, b):
            assert bus_.recv(2.0).arbitration_id == 0x1B0
        plain.shutdown()
        assert wait_until(lambda: hub.n_clients == 2)
        assert a.dropped == b.dropped == 0
    finally:
        a.shutdown()
        b.shutdown()


def test_without_a_relayed_client_the_hub_reads_no_frame():
    quiet = CanHub()  # no callback: nobody needs the relay
    a, b = LoopbackBus(quiet.address, direct=True), LoopbackBus(quiet.address, direct=True)
    try:
        for i in range(100):
            a.send(msg(i))
        assert all(b.recv(2.0) is not None for _ in range(100))
        assert quiet.stats["frames"] == 0
    finally:
        a.shutdown()
        b.shutdown()
        quiet.close()


def test_a_malformed_datagram_is_counted_and_dropped(hub):
    a = LoopbackBus(hub.address, direct=True)
    try:
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.sendto(b"\x00" * 24, a._own)  # version 0: no record of this wire
        good = pack_frame(msg(7))
        raw.sendto(good + b"\x01\x02", a._own)  # a cut record after a good one: all dropped
        raw.sendto(good, a._own)
        raw.close()
        got = a.recv(2.0)
        assert got is not None and struct.unpack("<I", bytes(got.data[:4]))[0] == 7
        assert a.recv(0.1) is None and a.bad_datagrams == 2
    finally:
        a.shutdown()


def test_open_can_opens_the_rigs_loopback_buses_direct(hub):
    bus_ = open_can(f"loopback:{hub.address}")
    plain = open_can(f"loopback:{hub.address}", direct=False)
    try:
        assert bus_._udp is not None and plain._udp is None
    finally:
        bus_.shutdown()
        plain.shutdown()
