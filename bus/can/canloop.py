"""A software CAN bus on loopback TCP, for kernels without SocketCAN.

The machines the rig runs on have no ``AF_CAN`` (errno 97), and python-can's own
network buses are either in-process (``virtual``) or multicast (``udp_multicast``,
forbidden here). So a :class:`CanHub` plays the bus: a TCP server on 127.0.0.1 that
relays every frame a client sends to every *other* client, in the order it read them,
and can hand every frame to a callback. :class:`LoopbackBus` is the python-can client; it
is registered as interface ``forcerig_loopback`` (entry point in pyproject.toml), so
``can.Bus(interface="forcerig_loopback", channel="127.0.0.1:PORT")`` works, and it
behaves as a SocketCAN bus does for python-can users:

- ``msg.timestamp`` of a received frame is the *sender's* ``time.time()`` at send (from
  ``time.time_ns()``, carried in the record), the same on every receiver and on the
  hub's callback: when the frame was on the bus, not when a (possibly lagging) reader
  got to it. SocketCAN stamps in the kernel, microseconds after the send on one host;
  the hub's TCP hop can take milliseconds, so stamping at the receiver would say when
  the reader read. As on SocketCAN and python-can's virtual bus, the timestamp of the
  Message passed to ``send`` is ignored: a forwarded or replayed frame is stamped anew.
- CAN FD with ``fd=True`` (as ``can.Bus(..., fd=True)`` for SocketCAN): up to 64 data
  bytes, bit-rate switch and error state indicator kept. A payload whose length is no
  FD length is padded with zeros to the next one (12, 16, 20, 24, 32, 48, 64), as
  SocketCAN and a CAN FD controller do. Without ``fd=True`` a bus sends classic frames
  only and skips FD frames it receives (counted in ``fd_frames_skipped``), as a CAN_RAW
  socket without CAN_RAW_FD_FRAMES does.
- ``receive_own_messages=True`` gets the bus its own frames back, with ``is_rx=False``,
  in the hub's order (every client sees one order, as on a bus); frames from others have
  ``is_rx=True``; ``channel`` is the hub's address. Default: a sender does not get its own
  frames (SocketCAN's default is the other way; the rig's nodes rely on this one). On a
  vcan, python-can marks every frame sent from the same host ``is_rx=False`` (the kernel
  flags them MSG_DONTROUTE); here, as on a real bus and python-can's virtual bus, only a
  bus's own frames are.

**Direct mode** (``LoopbackBus(..., direct=True)``, what the rig's own nodes open): no relay
process wakes for every frame. Each direct bus binds a UDP socket on 127.0.0.1 and tells
the hub its address (a control record); the hub keeps the members' list and sends it to
every direct bus whenever it changes, and a direct bus sends each frame itself, one
datagram to each member (the frames of one ``send_many`` in one datagram). The hub
stays the bus for everyone else: a client that never says it is direct (python-can's
``LoopbackBus`` by default, a raw TCP client written from this page, a candump-style
reader) is relayed to as before, and while there is one the hub is itself a member and
relays the direct buses' frames to it. What direct mode gives up: the frames of two
senders may interleave differently at two readers (each sender's own stay in order); a
frame that cannot be queued at a reader (its socket buffer full) is dropped and counted
(``dropped``), as a CAN controller overruns; a malformed datagram is counted
(``bad_datagrams``) and dropped. A direct bus's constructor returns once the hub's
list holds it, so a frame sent after another direct bus was opened reaches it. A direct
bus's ``recv_records`` also gives each frame's arrival in this process, the kernel's
stamp of its datagram (``SO_TIMESTAMPNS``).

Control records (hub <-> direct bus, on the TCP stream) are classic records whose byte 15
is ``CONTROL`` (1) and whose arbitration id is the command: ``CTRL_JOIN`` (bus -> hub,
data: the bus's UDP port, uint16 LE), ``CTRL_MEMBERS`` (hub -> bus, data[0..1]: how many
``CTRL_MEMBER`` records follow, each with a member's UDP port as data). A hub that does
not know them disconnects such a client, as it does any malformed record.

Wire format, both directions: a stream of records, each a 16-byte header and its data
(little endian). The kind gives the size, as SocketCAN's 16-byte ``can_frame`` and
72-byte ``canfd_frame`` do: a classic record is 24 bytes (``RECORD``,
``struct.Struct("<QIBBBB8s")``, as big as the version-1 record it replaces), an FD
record 80 (``RECORD_FD``, ``"<QIBBBB64s"``), so the 1 kHz sensor's frames cost no more
than before and a reader finds the next record from the header alone.

====== ====== ===============================================================
offset size   field
====== ====== ===============================================================
0      8      timestamp_ns: sender's ``time.time_ns()`` at send (uint64)
8      4      arbitration_id (uint32; 11 or 29 bits)
12     1      length: data bytes; classic 0..8 (a remote frame: the DLC asked
              for), FD one of 0..8, 12, 16, 20, 24, 32, 48, 64
13     1      flags: bit 0 extended id, 1 remote frame, 2 error frame, 3 CAN FD,
              4 bit-rate switch, 5 error state indicator (4 and 5 only with 3;
              no remote FD frame), 6 echo (client -> hub: send this frame back
              to me too; hub -> client: this is your own frame)
14     1      version: WIRE_VERSION = 2 (version 1 had zero padding here, so its
              records are refused)
15     1      reserved, zero
16     8|64   data: 8 bytes (classic) or 64 (FD), the first ``length`` used,
              the rest zero
====== ====== ===============================================================

A frame that cannot be sent unchanged is refused with an error, never cut (more than
8 bytes without FD, more than 64, an id out of range). A client that sends a malformed
record (bad version, length, flags or reserved byte) is disconnected: the stream cannot
be trusted after it. A client that stops reading gets frames dropped once MAX_BACKLOG
bytes are queued for it (counted in ``CanHub.stats["dropped"]``), as a CAN controller
overruns, instead of stalling the hub for everyone.
"""

from __future__ import annotations

import collections
import contextlib
import ipaddress
import logging
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from typing import Any, Final

import can

from forcerig.errors import BusError

__all__ = [
    "FD_LENGTHS",
    "RECORD",
    "RECORD_FD",
    "WIRE_VERSION",
    "CanHub",
    "LoopbackBus",
    "LoopbackBusError",
    "pack_frame",
    "parse_loopback_address",
    "unpack_frame",
]

LOG = logging.getLogger(__name__)

WIRE_VERSION: Final = 2
HEADER_SIZE: Final = 16
RECORD: Final = struct.Struct("<QIBBBB8s")  # classic frame, 24 bytes
RECORD_FD: Final = struct.Struct("<QIBBBB64s")  # CAN FD frame, 80 bytes
_CLASSIC_SIZE: Final = RECORD.size
_FD_SIZE: Final = RECORD_FD.size
FLAG_EXTENDED: Final = 0x01
FLAG_REMOTE: Final = 0x02
FLAG_ERROR: Final = 0x04
FLAG_FD: Final = 0x08
FLAG_BRS: Final = 0x10
FLAG_ESI: Final = 0x20
FLAG_ECHO: Final = 0x40
#: The data lengths a CAN FD frame can have (its 4-bit DLC codes 0..15).
FD_LENGTHS: Final = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: Bytes queued for one slow client before its frames are dropped (~170k classic frames).
MAX_BACKLOG: Final = 4 << 20
CONTROL: Final = 1  # header byte 15 of a control record (direct mode)
CTRL_JOIN: Final = 1  # bus -> hub: "I am direct, my UDP port is data"
CTRL_MEMBERS: Final = 2  # hub -> bus: the members' list follows (data: their count)
CTRL_MEMBER: Final = 3  # hub -> bus: one member's UDP port (data)
_PORT: Final = struct.Struct("<H")
#: Receive buffer asked for a direct bus's datagrams (the kernel caps it at rmem_max,
#: ~208 KiB by default: ~270 small datagrams, a quarter second of the sensor's at 1 kHz)
DGRAM_RCVBUF: Final = 4 << 20
SO_TIMESTAMPNS: Final = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC: Final = struct.Struct("@qq")  # struct timespec of SCM_TIMESTAMPNS (64-bit Linux)


def _record_kinds() -> dict[bytes, tuple[struct.Struct, bool, bool, bool, bool]]:
    """Header bytes 12..15 (length, flags, version, reserved) of every valid record -> its
    layout and (extended, remote, error, FD or echo) from its flags.

    One dict lookup validates a header and decodes its flags (the hot path's cost).
    """
    kinds = {}
    tail = bytes((WIRE_VERSION, 0))
    for flags in range(FLAG_ECHO << 1):
        if flags & FLAG_FD:
            if flags & FLAG_REMOTE:
                continue
            lengths, layout = FD_LENGTHS, RECORD_FD
        else:
            if flags & (FLAG_BRS | FLAG_ESI):
                continue
            lengths, layout = range(9), RECORD
        kind = (layout, bool(flags & FLAG_EXTENDED), bool(flags & FLAG_REMOTE),
                bool(flags & FLAG_ERROR), bool(flags & (FLAG_FD | FLAG_ECHO)))
        for n in lengths:
            kinds[bytes((n, flags)) + tail] = kind
    return kinds


_KINDS: Final = _record_kinds()
#: Header bytes 12..15 of every valid control record (classic, no flags).
_CONTROL_KEYS: Final = frozenset(bytes((n, 0, WIRE_VERSION, CONTROL)) for n in range(9))


def control_record(command: int, data: bytes = b"") -> bytes:
    """A control record (direct mode): ``command`` in the id field, up to 8 data bytes."""
    return RECORD.pack(0, command, len(data), 0, WIRE_VERSION, CONTROL, data)


def _parse_controls(buf: bytearray) -> tuple[list[tuple[int, bytes]], int]:
    """The whole control records at the start of ``buf``, and the bytes they took; a record
    that is no control record is a protocol error (ValueError)."""
    out, off = [], 0
    while off + _CLASSIC_SIZE <= len(buf):
        key = bytes(buf[off + 12 : off + 16])
        if key not in _CONTROL_KEYS:
            raise ValueError("expected a control record, got header "
                             f"{bytes(buf[off:off + 16]).hex()}")
        _ts, cmd, n, _f, _v, _r, data = RECORD.unpack_from(buf, off)
        out.append((cmd, data[:n]))
        off += _CLASSIC_SIZE
    return out, off
#: Header bytes 12..15 -> record size, for the hub (which only relays).
_SIZES: Final = {key: kind[0].size for key, kind in _KINDS.items()}
_FD_PAD: Final = tuple(min(n for n in FD_LENGTHS if n >= k) for k in range(65))

FrameCallback = Callable[[can.Message, int], None]


class LoopbackBusError(BusError, can.CanOperationError):
    """A loopback bus failure; both a rig BusError and a python-can CanOperationError.

    Code around python-can (Notifier, periodic tasks) catches ``can.CanError`` and
    rig code catches ``BusError``; this is both, as RigTimeoutError is also a TimeoutError.
    """


def pack_frame(msg: can.Message, timestamp_ns: int | None = None, echo: bool = False) -> bytes:
    """One wire record for ``msg``; LoopbackBusError if it cannot be sent unchanged.

    ``timestamp_ns`` is the record's bus time (default: ``time.time_ns()`` now;
    ``msg.timestamp`` is not used). ``echo`` asks the hub to send the frame back to its
    sender too (receive_own_messages). An FD payload is padded to the next FD length.
    """
    data = msg.data or b""
    n = len(data)
    flags = (
        (FLAG_EXTENDED if msg.is_extended_id else 0)
        | (FLAG_REMOTE if msg.is_remote_frame else 0)
        | (FLAG_ERROR if msg.is_error_frame else 0)
        | (FLAG_ECHO if echo else 0)
    )
    if msg.is_fd:
        if msg.is_remote_frame:
            raise LoopbackBusError("CAN FD has no remote frames")
        if n > 64:
            raise LoopbackBusError(f"a CAN FD frame carries at most 64 data bytes, got {n}")
        flags |= (
            FLAG_FD
            | (FLAG_BRS if msg.bitrate_switch else 0)
            | (FLAG_ESI if msg.error_state_indicator else 0)
        )
        layout, length = RECORD_FD, _FD_PAD[n]
    else:
        if n > 8 or msg.dlc > 8:
            raise LoopbackBusError(
                f"a classic CAN frame carries at most 8 data bytes, got dlc={msg.dlc} with "
                f"{n} bytes (is_fd=True and a bus opened with fd=True send CAN FD)"
            )
        layout, length = RECORD, (msg.dlc if msg.is_remote_frame else n)
    limit = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    if not 0 <= msg.arbitration_id <= limit:
        raise LoopbackBusError(f"arbitration id {msg.arbitration_id:#x} out of range")
    ts = time.time_ns() if timestamp_ns is None else timestamp_ns
    return layout.pack(ts, msg.arbitration_id, length, flags, WIRE_VERSION, 0, data)


def unpack_frame(record: bytes, channel: str | None = None) -> can.Message:
    """The message in one wire record; ValueError if malformed.

    ``timestamp`` is the sender's (the record's, in s); ``is_rx`` is False only for a
    frame the hub echoed to its own sender.
    """
    kind = _KINDS.get(record[12:16])
    if kind is None or kind[0].size != len(record):
        raise ValueError(f"malformed loopback CAN record: header {record[:16].hex()}, "
                         f"{len(record)} bytes")
    ts, aid, length, flags, _version, _reserved, data = kind[0].unpack(record)
    return _message_of(ts, aid, flags, length, data[:length], channel)


def _message_of(ts: int, aid: int, flags: int, length: int, data: bytes,
                channel: str | None) -> can.Message:
    """The can.Message of a record's fields (``data``: the ``length`` bytes used)."""
    remote = bool(flags & FLAG_REMOTE)
    msg = can.Message(
        timestamp=ts / 1e9,
        arbitration_id=aid,
        is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=remote,
        is_error_frame=bool(flags & FLAG_ERROR),
        dlc=length,
        data=None if remote else data,
        channel=channel,
        check=False,
    )
    if flags & (FLAG_FD | FLAG_ECHO):  # set after: the common classic frame pays nothing
        msg.is_fd = bool(flags & FLAG_FD)
        msg.bitrate_switch = bool(flags & FLAG_BRS)
        msg.error_state_indicator = bool(flags & FLAG_ESI)
        msg.is_rx = not flags & FLAG_ECHO
    return msg


def _parse_datagram(dgram: bytes) -> list[tuple[int, int, int, int, bytes]] | None:
    """The frames of one datagram as ``recv_records`` gives them, or None if any record is
    malformed (a datagram is whole or nothing)."""
    out, off, n = [], 0, len(dgram)
    while off < n:
        kind = _KINDS.get(dgram[off + 12 : off + 16])
        if kind is None or off + kind[0].size > n:
            return None
        ts, aid, length, flags, _v, _r, data = kind[0].unpack_from(dgram, off)
        out.append((ts, aid, flags, length, b"" if flags & FLAG_REMOTE else data[:length]))
        off += kind[0].size
    return out or None


#: Bytes of records in one datagram at most (whole records only).
_MAX_DATAGRAM: Final = 60000


def datagrams(records: list[bytes]) -> list[bytes]:
    """Records joined into datagrams of at most _MAX_DATAGRAM bytes, none cut."""
    out, cur, size = [], [], 0
    for rec in records:
        if size + len(rec) > _MAX_DATAGRAM and cur:
            out.append(b"".join(cur))
            cur, size = [], 0
        cur.append(rec)
        size += len(rec)
    if cur:
        out.append(b"".join(cur))
    return out


def split_datagram(dgram: bytes) -> list[bytes] | None:
    """The records of one datagram (direct mode), or None if any is malformed (a datagram
    is whole or nothing: the reader counts it and drops it)."""
    out, off, n = [], 0, len(dgram)
    while off < n:
        size = _SIZES.get(dgram[off + 12 : off + 16])
        if size is None or off + size > n:
            return None
        out.append(dgram[off : off + size])
        off += size
    return out if out else None


def parse_loopback_address(address: str) -> tuple[str, int]:
    """``"127.0.0.1:PORT"`` -> (host, port); LoopbackBusError unless host is 127.0.0.0/8."""
    host, sep, port_s = str(address).rpartition(":")
    try:
        port = int(port_s)
        is_loopback = ipaddress.IPv4Address(host).is_loopback
    except ValueError:
        raise LoopbackBusError(
            f"loopback CAN address must be '127.0.0.1:PORT', got {address!r}"
        ) from None
    if not sep or not 0 < port < 65536:
        raise LoopbackBusError(f"loopback CAN address needs a port 1..65535, got {address!r}")
    if not is_loopback:
        raise LoopbackBusError(
            f"loopback CAN only connects to 127.0.0.0/8 (traffic stays on this host), "
            f"got {address!r}"
        )
    return host, port


class _Client:
    """Hub-side state of one connection."""

    __slots__ = ("inbuf", "name", "outbuf", "sock", "udp", "want_write")

    def __init__(self, sock: socket.socket, name: str) -> None:
        self.sock = sock
        self.name = name
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.want_write = False  # registered for EVENT_WRITE (a backlog is waiting)
        self.udp = 0  # direct mode: the UDP port it reads its frames on (0: relayed to)


class CanHub:
    """The bus: relays each frame from one client to all the others, in arrival order.

    A frame whose record asks for an echo also goes back to its sender, at the same place
    in the order. Runs a selectors loop in a daemon thread. ``on_frame(msg, recv_ns)`` is
    called in that thread for every frame the hub reads (recv_ns = ``time.monotonic_ns()``
    when the hub read it, msg.timestamp the sender's wall time); it must be quick, and an
    exception in it is logged and counted, never allowed to stop the bus. Use as a context
    manager or call close().
    """

    def __init__(
        self,
        port: int = 0,
        on_frame: FrameCallback | None = None,
        host: str = "127.0.0.1",
    ) -> None:
        parse_loopback_address(f"{host}:{port or 1}")
        self._on_frame = on_frame
        self._sel = selectors.DefaultSelector()
        self._clients: dict[int, _Client] = {}
        self.stats: dict[str, int] = dict.fromkeys(
            (
                "frames",
                "clients_accepted",
                "clients_closed",
                "dropped",
                "bad_records",
                "bad_datagrams",
                "callback_errors",
            ),
            0,
        )
        self._host = host
        # direct mode: the hub's own member socket, for the clients it relays to
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.bind((host, 0))
        self._udp.setblocking(False)
        with contextlib.suppress(OSError):
            self._udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, DGRAM_RCVBUF)
        self._udp_port = int(self._udp.getsockname()[1])
        self._members: tuple[int, ...] = ()  # the list the direct clients were last sent
        self._listener = socket.create_server((host, port), backlog=16)
        self._listener.setblocking(False)
        bound_host, bound_port = self._listener.getsockname()[:2]
        self._port = int(bound_port)
        self._address = f"{bound_host}:{bound_port}"
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._sel.register(self._udp, selectors.EVENT_READ, "udp")
        self._stop = threading.Event()
        self._changed = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=f"CanHub:{self.port}", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """The TCP port the hub listens on."""
        return self._port

    @property
    def address(self) -> str:
        """``"127.0.0.1:PORT"``, the channel for LoopbackBus / ``loopback:`` specs."""
        return self._address

    @property
    def n_clients(self) -> int:
        """Currently connected clients (each counted once the direct buses know of it)."""
        with self._changed:
            return len(self._clients)

    def wait_for_clients(self, n: int, timeout: float | None = 5.0) -> bool:
        """Block until at least ``n`` clients are connected; False on timeout.

        A client that has connected but not yet been accepted by the relay thread misses
        frames (as a node that is not yet on a real bus does): wait here before sending.
        """
        with self._changed:
            return self._changed.wait_for(lambda: len(self._clients) >= n, timeout)

    def close(self, timeout: float = 2.0) -> None:
        """Stop the relay thread and close every socket (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        self._thread.join(timeout)

    def __enter__(self) -> CanHub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- relay thread --------------------------------------------------------------

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                for key, events in self._sel.select(timeout=0.5):
                    if key.data is None:
                        self._accept()
                    elif key.data == "wake":
                        with contextlib.suppress(OSError):
                            self._wake_r.recv(64)
                    elif key.data == "udp":
                        self._read_udp()
                    else:
                        client: _Client = key.data
                        if events & selectors.EVENT_READ:
                            self._read(client)
                        if events & selectors.EVENT_WRITE and client.sock.fileno() in self._clients:
                            self._flush(client)
        except Exception:  # pragma: no cover - a bug in the hub; never hang callers
            LOG.exception("CanHub relay thread failed")
        finally:
            for client in list(self._clients.values()):
                self._drop(client)
            for s in (self._listener, self._wake_r, self._wake_w, self._udp):
                with contextlib.suppress(OSError):
                    s.close()
            self._sel.close()

    def _accept(self) -> None:
        try:
            sock, peer = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock, f"{peer[0]}:{peer[1]}")
        # counted (wait_for_clients) only once the direct buses have the list it changes
        with self._changed:
            self._clients[sock.fileno()] = client
            self._sel.register(sock, selectors.EVENT_READ, client)
            self.stats["clients_accepted"] += 1
            self._tell_members()
            self._changed.notify_all()

    def _read(self, client: _Client) -> None:
        try:
            chunk = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(client)
            return
        recv_ns = time.monotonic_ns()
        if client.inbuf:  # the rest of a record the last read cut
            client.inbuf += chunk
            data = bytes(client.inbuf)
        else:
            data = chunk
        size_of, on_frame = _SIZES, self._on_frame
        others = [c for c in self._clients.values() if c is not client and not c.udp]
        direct = [c.udp for c in self._clients.values() if c is not client and c.udp]
        to_direct: list[bytes] = []
        n_data = len(data)
        off = n_frames = 0
        echoed = False
        try:
            while off + HEADER_SIZE <= n_data:
                size = size_of.get(data[off + 12 : off + 16])
                if size is None and data[off + 12 : off + 16] in _CONTROL_KEYS:
                    if off + _CLASSIC_SIZE > n_data:
                        break
                    if not self._control(client, data[off : off + _CLASSIC_SIZE]):
                        return
                    off += _CLASSIC_SIZE
                    continue
                if size is None:
                    self.stats["bad_records"] += 1
                    LOG.warning("CanHub: malformed record from %s (header %s), disconnecting it",
                                client.name, data[off : off + HEADER_SIZE].hex())
                    self._drop(client)
                    return
                end = off + size
                if end > n_data:
                    break
                rec = data[off:end]
                flags = data[off + 13]
                if flags & FLAG_ECHO:  # the sender's copy keeps the bit: "your own frame"
                    self._queue(client, rec)
                    echoed = True
                    rec = rec[:13] + bytes((flags & ~FLAG_ECHO,)) + rec[14:]
                for other in others:
                    self._queue(other, rec)
                if direct:
                    to_direct.append(rec)
                if on_frame is not None:
                    self._notify(rec, recv_ns)
                n_frames += 1
                off = end
        finally:
            if off < n_data or client.inbuf:
                client.inbuf = bytearray(data[off:])
            if to_direct:
                self._send_direct(to_direct, direct)
            # one send per client for all the records of this read (a sensor's A and B
            # frames usually come in one read): syscalls, not Python, were the hub's cost
            for other in (*others, client) if echoed else others:
                if other.outbuf and not other.want_write:
                    self._flush(other)
            # counted once handed to the receivers' sockets (or queued for a slow one):
            # a test that sees the count can wait on the receivers' kernel buffers alone
            self.stats["frames"] += n_frames

    # -- direct mode -------------------------------------------------------------------
    def _control(self, client: _Client, rec: bytes) -> bool:
        """A control record from ``client``; False if it was refused (and the client let go)."""
        _ts, cmd, n, _f, _v, _r, data = RECORD.unpack(rec)
        if cmd != CTRL_JOIN or n != _PORT.size:
            self.stats["bad_records"] += 1
            LOG.warning("CanHub: bad control record from %s (%s), disconnecting it",
                        client.name, rec.hex())
            self._drop(client)
            return False
        client.udp = _PORT.unpack(data[:n])[0]
        self._tell_members()
        return True

    def _tell_members(self) -> None:
        """Send the members' list to every direct client, if it changed: the direct clients'
        UDP ports, and the hub's own while it relays to a client that is not direct."""
        members = [c.udp for c in self._clients.values() if c.udp]
        if self._on_frame is not None or any(not c.udp for c in self._clients.values()):
            members.append(self._udp_port)
        if tuple(members) == self._members:
            return
        self._members = tuple(members)
        msg = control_record(CTRL_MEMBERS, _PORT.pack(len(members))) + b"".join(
            control_record(CTRL_MEMBER, _PORT.pack(port)) for port in members)
        for c in list(self._clients.values()):
            if c.udp:
                self._queue(c, msg)
                if not c.want_write:
                    self._flush(c)

    def _send_direct(self, records: list[bytes], ports: list[int]) -> None:
        """Frames read from a relayed client, to the direct clients (datagrams of whole
        records)."""
        for dgram in datagrams(records):
            for port in ports:
                try:
                    self._udp.sendto(dgram, (self._host, port))
                except OSError:  # its buffer full, or it has just gone
                    self.stats["dropped"] += 1

    def _read_udp(self) -> None:
        """Datagrams of the direct clients: relayed to the clients that are not direct."""
        while True:
            try:
                dgram = self._udp.recv(1 << 16)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            recs = split_datagram(dgram)
            if recs is None:
                self.stats["bad_datagrams"] += 1
                continue
            recv_ns = time.monotonic_ns()
            relayed = [c for c in self._clients.values() if not c.udp]
            for rec in recs:
                for c in relayed:
                    self._queue(c, rec)
                if self._on_frame is not None:
                    self._notify(rec, recv_ns)
            for c in relayed:
                if c.outbuf and not c.want_write:
                    self._flush(c)
            self.stats["frames"] += len(recs)

    def _notify(self, rec: bytes, recv_ns: int) -> None:
        """Hand one frame to ``on_frame`` (its failures are counted, never raised)."""
        assert self._on_frame is not None
        try:
            self._on_frame(unpack_frame(rec, channel=self._address), recv_ns)
        except Exception:
            self.stats["callback_errors"] += 1
            LOG.exception("CanHub on_frame callback failed")

    def _queue(self, client: _Client, rec: bytes) -> None:
        if len(client.outbuf) + len(rec) > MAX_BACKLOG:
            self.stats["dropped"] += 1
            return
        client.outbuf += rec

    def _flush(self, client: _Client) -> None:
        try:
            sent = client.sock.send(client.outbuf)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(client)
            return
        del client.outbuf[:sent]
        want = bool(client.outbuf)
        if want != client.want_write:  # epoll_ctl only when the interest changes
            client.want_write = want
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want else 0)
            with contextlib.suppress(KeyError, ValueError):
                self._sel.modify(client.sock, events, client)

    def _drop(self, client: _Client) -> None:
        fd = client.sock.fileno()
        if self._clients.pop(fd, None) is None:
            return
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(client.sock)
        with contextlib.suppress(OSError):
            client.sock.close()
        self.stats["clients_closed"] += 1
        if not self._stop.is_set():
            self._tell_members()
        with self._changed:
            self._changed.notify_all()


class LoopbackBus(can.BusABC):
    """python-can client of a :class:`CanHub` (interface ``forcerig_loopback``).

    ``channel`` is the hub address ``"127.0.0.1:PORT"``; any other host is refused so
    that bus traffic stays on this machine. Received messages carry the sender's
    timestamp, ``is_rx`` and ``channel``; ``receive_own_messages=True`` gets this bus's
    own frames back (``is_rx=False``), ``fd=True`` sends and receives CAN FD frames (see
    the module doc). Other python-can options (bitrate, ...) are accepted and ignored.
    """

    def __init__(
        self,
        channel: str,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        fd: bool = False,
        connect_timeout: float = 5.0,
        direct: bool = False,
        **kwargs: Any,
    ) -> None:
        host, port = parse_loopback_address(str(channel))
        try:
            sock = socket.create_connection((host, port), timeout=connect_timeout)
        except OSError as exc:
            raise LoopbackBusError(f"cannot connect to CAN hub at {channel}: {exc}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._sock = sock
        self._rbuf = bytearray()
        self._send_lock = threading.Lock()
        self._recv_lock = threading.Lock()  # held while a recv is in progress
        self._sel = selectors.DefaultSelector()
        self._sel.register(sock, selectors.EVENT_READ)
        self.channel_info = f"forcerig loopback CAN {channel}" + (" (CAN FD)" if fd else "")
        self._channel = str(channel)
        self._receive_own = bool(receive_own_messages)
        self._fd = bool(fd)
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        #: FD frames received and skipped because this bus was opened without fd=True.
        self.fd_frames_skipped = 0
        #: direct mode: frames not sent to a member (its buffer full), malformed datagrams
        self.dropped = 0
        self.bad_datagrams = 0
        self._udp: socket.socket | None = None
        self._members: list[tuple[str, int]] = []  # direct: the others' UDP addresses
        self._ctrl = bytearray()  # direct: control records read from the hub, not yet whole
        self._listing: list[int] | None = None  # direct: a members' list being read
        self._want = 0  # direct: how many members the list being read has
        self._hub_gone = ""
        self._in_list = False  # direct: the hub's last members' list holds this bus
        # direct: the frames received, parsed once (as recv_records gives them), and each
        # one's arrival (the kernel's stamp of its datagram, monotonic ns)
        self._frames: collections.deque[tuple[int, int, int, int, bytes]] = collections.deque()
        self._arrivals: collections.deque[int] = collections.deque()
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        if direct:
            self._go_direct(host, connect_timeout)

    # -- direct mode ---------------------------------------------------------------------
    def _go_direct(self, host: str, timeout: float) -> None:
        """Bind this bus's UDP socket, join, and wait for a members' list that holds it."""
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            udp.bind((host, 0))
            with contextlib.suppress(OSError):
                udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, DGRAM_RCVBUF)
            with contextlib.suppress(OSError):
                udp.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            udp.setblocking(False)
            self._udp, self._own = udp, (host, int(udp.getsockname()[1]))
            self._sel.unregister(self._sock)
            self._sel.register(self._sock, selectors.EVENT_READ, "hub")
            self._sel.register(udp, selectors.EVENT_READ, "udp")
            self._send_record(control_record(CTRL_JOIN, _PORT.pack(self._own[1])), timeout)
            deadline = time.monotonic() + timeout
            while not self._in_list:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LoopbackBusError(f"CAN hub {self._channel} did not take this bus "
                                           f"as a direct member within {timeout:g} s")
                _wait_readable(self._sock, left)
                self._pump_control()
        except BaseException:
            self._is_shutdown = True  # never opened: nothing for shutdown() to do
            udp.close()
            self._sel.close()
            self._sock.close()
            raise

    def _pump_control(self) -> None:
        """Read what the hub sent (direct mode: members' lists), without waiting."""
        while True:
            try:
                chunk = self._sock.recv(1 << 16)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._hub_gone = f"receive from CAN hub {self._channel} failed: {exc}"
                return
            if not chunk:
                self._hub_gone = f"CAN hub {self._channel} closed the connection"
                return
            self._ctrl += chunk
            try:
                recs, used = _parse_controls(self._ctrl)
            except ValueError as exc:
                self._hub_gone = f"CAN hub {self._channel} sent a bad record: {exc}"
                return
            del self._ctrl[:used]
            for cmd, data in recs:
                if cmd == CTRL_MEMBERS:
                    self._listing, self._want = [], _PORT.unpack(data)[0]
                elif cmd == CTRL_MEMBER and self._listing is not None:
                    self._listing.append(_PORT.unpack(data)[0])
                if self._listing is not None and len(self._listing) == self._want:
                    host = self._own[0]
                    self._in_list = self._own[1] in self._listing
                    self._members = [(host, p) for p in self._listing if p != self._own[1]]
                    self._listing = None

    def _send_datagram(self, records: bytes, echo: bytes | None) -> None:
        """Direct mode: ``records`` to every member (``echo``, the same records marked as
        this bus's own, to this bus)."""
        if self._is_shutdown:
            raise LoopbackBusError(f"loopback CAN bus {self._channel} is shut down")
        self._pump_control()
        if self._hub_gone:
            raise LoopbackBusError(self._hub_gone)
        udp = self._udp
        assert udp is not None
        for addr in self._members:
            try:
                udp.sendto(records, addr)
            except (BlockingIOError, InterruptedError):
                self.dropped += 1  # that reader's buffer is full: as a controller overruns
            except OSError:
                self.dropped += 1  # a member gone between two lists
        if echo is not None:
            with contextlib.suppress(OSError):
                udp.sendto(echo, self._own)

    def _direct_send(self, msgs: list[can.Message]) -> None:
        for m in msgs:
            if m.is_fd and not self._fd:
                raise LoopbackBusError(
                    f"a CAN FD frame needs the bus opened with fd=True ({self._channel})")
        now = time.time_ns()
        recs = [pack_frame(m, now) for m in msgs]
        echo = None
        if self._receive_own:
            echo = b"".join(r[:13] + bytes((r[13] | FLAG_ECHO,)) + r[14:] for r in recs)
        self._send_datagram(b"".join(recs), echo)

    def _read_datagrams(self) -> int:
        """Direct mode: every datagram waiting, its frames parsed into ``_frames`` (a
        malformed one counted and dropped); returns how many frames came."""
        udp = self._udp
        assert udp is not None
        n = 0
        wall_minus_mono = time.time_ns() - time.monotonic_ns()
        while True:
            try:
                dgram, anc, _flags, _addr = udp.recvmsg(1 << 16, _TIMESPEC.size * 2)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError as exc:
                raise LoopbackBusError(f"loopback CAN bus {self._channel} closed: {exc}") from exc
            frames = _parse_datagram(dgram)
            if frames is None:
                self.bad_datagrams += 1
                continue
            arrived = 0  # the kernel's stamp of the datagram, as monotonic ns
            for level, kind, data in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and \
                        len(data) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(data)
                    arrived = sec * 1_000_000_000 + nsec - wall_minus_mono
            self._frames.extend(frames)
            self._arrivals.extend([arrived or time.monotonic_ns()] * len(frames))
            n += len(frames)

    def fileno(self) -> int:
        """The socket frames arrive on (the hub's, or in direct mode this bus's UDP socket),
        as SocketCAN's bus has."""
        return (self._udp or self._sock).fileno()

    def buffered(self) -> bool:
        """Whether bytes of frames were read from the socket and not yet returned by recv."""
        return bool(self._rbuf) or bool(self._frames)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame to the hub (all other clients get it), stamped now.

        ``timeout`` bounds the wait for socket buffer space before the record starts; once
        a record has started it is always completed, since a partial record would
        corrupt the stream. Raises LoopbackBusError (a can.CanOperationError too).
        """
        if self._udp is not None:
            self._direct_send([msg])
            return
        self._send_record(self._pack(msg), timeout)

    def _pack(self, msg: can.Message) -> bytes:
        if msg.is_fd and not self._fd:
            raise LoopbackBusError(
                f"a CAN FD frame needs the bus opened with fd=True ({self._channel})"
            )
        return pack_frame(msg, echo=self._receive_own)

    def _send_record(self, record: bytes, timeout: float | None) -> None:
        if self._is_shutdown:
            raise LoopbackBusError(f"loopback CAN bus {self._channel} is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        view = memoryview(record)
        with self._send_lock:
            while view:
                try:
                    n = self._sock.send(view)
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError as exc:
                    raise LoopbackBusError(
                        f"send to CAN hub {self._channel} failed: {exc}"
                    ) from exc
                view = view[n:]
                if not view:
                    return
                started = len(view) < len(record)
                wait = None
                if deadline is not None and not started:
                    wait = deadline - time.monotonic()
                    if wait <= 0:
                        raise LoopbackBusError(f"send to CAN hub {self._channel} timed out")
                _wait_writable(self._sock, wait)

    def send_many(self, msgs: list[can.Message], timeout: float | None = None) -> None:
        """Send frames back to back in one write (the hub relays them in one read too; in
        direct mode, one datagram to each member)."""
        if self._udp is not None:
            self._direct_send(msgs)
            return
        record = b"".join([self._pack(m) for m in msgs])
        self._send_record(record, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """One frame from the hub, waiting up to ``timeout`` s (None = forever)."""
        with self._recv_lock:
            return self._recv_locked(timeout)

    def _recv_locked(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        rbuf = self._rbuf
        while True:
            while self._frames:  # direct mode: parsed as they came
                ts, aid, flags, length, data = self._frames.popleft()
                self._arrivals.popleft()
                if flags & FLAG_FD and not self._fd:
                    self.fd_frames_skipped += 1
                    continue
                return _message_of(ts, aid, flags, length, data, self._channel), False
            if len(rbuf) >= _CLASSIC_SIZE:  # a header, and maybe a whole record
                fd = rbuf[13] & FLAG_FD
                size = _FD_SIZE if fd else _CLASSIC_SIZE
                if len(rbuf) >= size:
                    rec = bytes(rbuf[:size])
                    del rbuf[:size]
                    if fd and not self._fd:
                        self.fd_frames_skipped += 1
                        continue
                    try:
                        return unpack_frame(rec, channel=self._channel), False
                    except ValueError as exc:
                        raise LoopbackBusError(
                            f"CAN hub {self._channel} sent a bad record: {exc}"
                        ) from exc
            if self._is_shutdown:
                raise LoopbackBusError(f"loopback CAN bus {self._channel} is shut down")
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready = self._sel.select(wait)
            except (OSError, ValueError) as exc:  # closed by shutdown() in another thread
                raise LoopbackBusError(f"loopback CAN bus {self._channel} closed: {exc}") from exc
            if not ready:
                if deadline is not None and time.monotonic() >= deadline:
                    return None, False
                continue
            if self._udp is not None:  # direct: frames on our socket, lists from the hub
                for key, _ev in ready:
                    if key.data == "hub":
                        self._pump_control()
                    else:
                        self._read_datagrams()
                if self._hub_gone:
                    raise LoopbackBusError(self._hub_gone)
                continue
            try:
                chunk = self._sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                raise LoopbackBusError(
                    f"receive from CAN hub {self._channel} failed: {exc}"
                ) from exc
            if not chunk:
                raise LoopbackBusError(f"CAN hub {self._channel} closed the connection")
            rbuf += chunk

    def recv_records(self, limit: int = 4096, arrivals: list[int] | None = None,
                     ) -> list[tuple[int, int, int, int, bytes]]:
        """Every frame already arrived (at most ``limit``), without waiting and without a
        can.Message each: ``(timestamp_ns, arbitration_id, flags, length, data)`` as the
        record carries them (``FLAG_*``; ``data`` the ``length`` bytes used, none for a
        remote frame, whose ``length`` is the DLC it asks for). ``arrivals``, if given,
        gets each returned frame's arrival in this process (direct mode: the kernel's
        stamp of its datagram, monotonic ns; 0 where it is not known).

        For a reader that takes frames in bulk, as the recorder does: a can.Message and
        python-can's recv per frame were most of its cost. FD frames on a bus opened
        without ``fd=True`` are skipped and counted, as :meth:`recv` does.
        """
        with self._recv_lock:
            if self._is_shutdown:
                raise LoopbackBusError(f"loopback CAN bus {self._channel} is shut down")
            rbuf = self._rbuf
            if self._udp is not None:  # direct: the datagrams waiting, and the hub's lists
                self._pump_control()
                if self._hub_gone:
                    raise LoopbackBusError(self._hub_gone)
                self._read_datagrams()
                frames, arr = self._frames, self._arrivals
                got: list[tuple[int, int, int, int, bytes]] = []
                while frames and len(got) < limit:
                    frame = frames.popleft()
                    arrived = arr.popleft()
                    if frame[2] & FLAG_FD and not self._fd:
                        self.fd_frames_skipped += 1
                        continue
                    got.append(frame)
                    if arrivals is not None:
                        arrivals.append(arrived)
                return got
            while True:
                try:
                    chunk = self._sock.recv(1 << 16)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:
                    raise LoopbackBusError(
                        f"receive from CAN hub {self._channel} failed: {exc}") from exc
                if not chunk:
                    raise LoopbackBusError(f"CAN hub {self._channel} closed the connection")
                rbuf += chunk
                # a read that did not fill the buffer took what there was: what comes after
                # it is for the next call (one syscall a call, not a second one to hear EAGAIN)
                if len(chunk) < 1 << 16 or len(rbuf) >= limit * _CLASSIC_SIZE:
                    break
            out: list[tuple[int, int, int, int, bytes]] = []
            off, n = 0, len(rbuf)
            while off + HEADER_SIZE <= n and len(out) < limit:
                kind = _KINDS.get(bytes(rbuf[off + 12 : off + 16]))
                if kind is None:
                    raise LoopbackBusError(f"CAN hub {self._channel} sent a bad record: header "
                                           f"{bytes(rbuf[off : off + HEADER_SIZE]).hex()}")
                size = kind[0].size
                if off + size > n:
                    break
                ts, aid, length, flags, _v, _r, data = kind[0].unpack_from(rbuf, off)
                off += size
                if flags & FLAG_FD and not self._fd:
                    self.fd_frames_skipped += 1
                    continue
                out.append((ts, aid, flags, length,
                            b"" if flags & FLAG_REMOTE else data[:length]))
                if arrivals is not None:
                    arrivals.append(0)  # the relayed stream does not say
            del rbuf[:off]
            return out

    def shutdown(self) -> None:
        """Close the connection to the hub (idempotent)."""
        if self._is_shutdown:
            return
        super().shutdown()
        # Half-close first: the hub reads every frame we sent, then sees EOF and closes
        # its side. Closing with unread frames in our receive buffer would send an RST,
        # and an RST makes the hub's kernel drop frames of ours it has not read yet (a
        # tare sent just before shutdown got lost that way). A recv() blocked in another
        # thread wakes on the hub's EOF; let it leave before closing, or closing would
        # drop its pending wake-up and it would sleep in epoll forever.
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_WR)
        idle = self._recv_lock.acquire(timeout=2.0)
        if idle:
            _drain_until_eof(self._sock, timeout=1.0)
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        try:
            with contextlib.suppress(OSError):
                self._sel.close()
            with contextlib.suppress(OSError):
                self._sock.close()
            if self._udp is not None:
                with contextlib.suppress(OSError):
                    self._udp.close()
        finally:
            if idle:
                self._recv_lock.release()


def _drain_until_eof(sock: socket.socket, timeout: float) -> None:
    """Read and discard until the peer closes (or ``timeout`` s pass)."""
    deadline = time.monotonic() + timeout
    with selectors.DefaultSelector() as sel:
        sel.register(sock, selectors.EVENT_READ)
        while (left := deadline - time.monotonic()) > 0:
            if not sel.select(left):
                return
            try:
                if not sock.recv(65536):
                    return
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                return


def _wait_readable(sock: socket.socket, timeout: float | None) -> None:
    with selectors.DefaultSelector() as sel:
        sel.register(sock, selectors.EVENT_READ)
        sel.select(timeout)


def _wait_writable(sock: socket.socket, timeout: float | None) -> None:
    with selectors.DefaultSelector() as sel:
        sel.register(sock, selectors.EVENT_WRITE)
        sel.select(timeout)
