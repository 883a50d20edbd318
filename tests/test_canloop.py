"""The loopback CAN hub and bus, and the CAN spec rules (no SocketCAN needed)."""

from __future__ import annotations

import socket
import struct
import threading
import time

import can
import numpy as np
import pytest

import forcerig.bus.canbus as canbus
from forcerig.bus.canbus import open_can, resolve_can_spec, vcan_available
from forcerig.bus.canloop import RECORD, CanHub, LoopbackBus, LoopbackBusError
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
    raw.sendall(RECORD.pack(0, 0x123, 9, 0, bytes(8)))  # dlc 9
    assert wait_until(lambda: hub.stats["bad_records"] == 1 and hub.n_clients == 2)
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
        with pytest.raises(LoopbackBusError) as info:
            b.send(fd)
        assert isinstance(info.value, BusError) and isinstance(info.value, can.CanError)
    finally:
        b.shutdown()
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
