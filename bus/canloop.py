"""A software CAN bus on loopback TCP, for kernels without SocketCAN.

The machines the rig runs on have no ``AF_CAN`` (errno 97), and python-can's own
network buses are either in-process (``virtual``) or multicast (``udp_multicast``,
forbidden here). So a :class:`CanHub` plays the bus: a TCP server on 127.0.0.1 that
relays every frame a client sends to every *other* client, in the order it read them
(like a real bus, a sender does not get its own frame back), and can hand every frame
to a callback (the recorder). :class:`LoopbackBus` is the python-can client; it is
registered as interface ``forcerig_loopback`` (entry point in pyproject.toml), so
``can.Bus(interface="forcerig_loopback", channel="127.0.0.1:PORT")`` works.

Wire format, both directions: a stream of fixed-size 24-byte records,
``struct.Struct("<QIBB2x8s")``:

====== ====== ===============================================================
offset size   field
====== ====== ===============================================================
0      8      timestamp_ns: sender's ``time.time_ns()`` at send (uint64)
8      4      arbitration_id (uint32; 11 or 29 bits)
12     1      dlc: number of data bytes, 0..8
13     1      flags: bit 0 extended id, bit 1 remote frame, bit 2 error frame
14     2      zero padding
16     8      data, the first dlc bytes used, the rest zero
====== ====== ===============================================================

Only classic CAN: a frame with more than 8 data bytes (CAN FD) is refused with an error,
never cut. A client that sends a malformed record (dlc > 8, unknown flags) is
disconnected: the stream cannot be trusted after it. A client that stops reading gets
frames dropped once MAX_BACKLOG bytes are queued for it (counted in
``CanHub.stats["dropped"]``), as a CAN controller overruns, instead of stalling the hub
for everyone.
"""

from __future__ import annotations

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
    "RECORD",
    "CanHub",
    "LoopbackBus",
    "LoopbackBusError",
    "pack_frame",
    "parse_loopback_address",
    "unpack_frame",
]

LOG = logging.getLogger(__name__)

RECORD: Final = struct.Struct("<QIBB2x8s")
FLAG_EXTENDED: Final = 0x01
FLAG_REMOTE: Final = 0x02
FLAG_ERROR: Final = 0x04
_FLAGS_KNOWN: Final = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR
#: Bytes queued for one slow client before its frames are dropped (~170k frames).
MAX_BACKLOG: Final = 4 << 20

FrameCallback = Callable[[can.Message, int], None]


class LoopbackBusError(BusError, can.CanOperationError):
    """A loopback bus failure; both a rig BusError and a python-can CanOperationError.

    Code around python-can (Notifier, periodic tasks) catches ``can.CanError`` and
    rig code catches ``BusError``; this is both, as RigTimeoutError is also a TimeoutError.
    """


def pack_frame(msg: can.Message, timestamp_ns: int | None = None) -> bytes:
    """One wire record for ``msg``; LoopbackBusError if it cannot be sent unchanged."""
    data = bytes(msg.data or b"")
    if msg.is_fd or len(data) > 8 or msg.dlc > 8:
        raise LoopbackBusError(
            f"loopback CAN carries classic frames only (<= 8 data bytes), got dlc={msg.dlc} "
            f"with {len(data)} bytes, is_fd={msg.is_fd}"
        )
    dlc = msg.dlc if msg.is_remote_frame else len(data)
    flags = (
        (FLAG_EXTENDED if msg.is_extended_id else 0)
        | (FLAG_REMOTE if msg.is_remote_frame else 0)
        | (FLAG_ERROR if msg.is_error_frame else 0)
    )
    limit = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    if not 0 <= msg.arbitration_id <= limit:
        raise LoopbackBusError(f"arbitration id {msg.arbitration_id:#x} out of range")
    ts = time.time_ns() if timestamp_ns is None else timestamp_ns
    return RECORD.pack(ts, msg.arbitration_id, dlc, flags, data.ljust(8, b"\0"))


def unpack_frame(record: bytes | memoryview, channel: str | None = None) -> can.Message:
    """The message in one wire record (timestamp = the sender's); ValueError if malformed."""
    ts, aid, dlc, flags, data = RECORD.unpack(record)
    if dlc > 8 or flags & ~_FLAGS_KNOWN:
        raise ValueError(f"malformed loopback CAN record: dlc={dlc} flags={flags:#x}")
    remote = bool(flags & FLAG_REMOTE)
    return can.Message(
        timestamp=ts / 1e9,
        arbitration_id=aid,
        is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=remote,
        is_error_frame=bool(flags & FLAG_ERROR),
        dlc=dlc,
        data=b"" if remote else data[:dlc],
        channel=channel,
        check=False,
    )


def _valid_record(record: bytes) -> bool:
    dlc, flags = record[12], record[13]
    return dlc <= 8 and not flags & ~_FLAGS_KNOWN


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

    __slots__ = ("inbuf", "name", "outbuf", "sock", "want_write")

    def __init__(self, sock: socket.socket, name: str) -> None:
        self.sock = sock
        self.name = name
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.want_write = False  # registered for EVENT_WRITE (a backlog is waiting)


class CanHub:
    """The bus: relays each frame from one client to all the others, in arrival order.

    Runs a selectors loop in a daemon thread. ``on_frame(msg, recv_ns)`` is called in that
    thread for every frame the hub reads (recv_ns = ``time.monotonic_ns()``, msg.timestamp
    the sender's wall time); it must be quick, and an exception in it is logged and
    counted, never allowed to stop the bus. Use as a context manager or call close().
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
                "callback_errors",
            ),
            0,
        )
        self._listener = socket.create_server((host, port), backlog=16)
        self._listener.setblocking(False)
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._stop = threading.Event()
        self._changed = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=f"CanHub:{self.port}", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """The TCP port the hub listens on."""
        return int(self._listener.getsockname()[1])

    @property
    def address(self) -> str:
        """``"127.0.0.1:PORT"``, the channel for LoopbackBus / ``loopback:`` specs."""
        return f"{self._listener.getsockname()[0]}:{self.port}"

    @property
    def n_clients(self) -> int:
        """Currently connected clients."""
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
            for s in (self._listener, self._wake_r, self._wake_w):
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
        self._clients[sock.fileno()] = client
        self._sel.register(sock, selectors.EVENT_READ, client)
        self.stats["clients_accepted"] += 1
        with self._changed:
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
        buf = client.inbuf
        buf += chunk
        n = len(buf) - len(buf) % RECORD.size
        if n == 0:
            return
        records = bytes(buf[:n])
        del buf[:n]
        others = [c for c in self._clients.values() if c is not client]
        try:
            for off in range(0, n, RECORD.size):
                rec = records[off : off + RECORD.size]
                if not _valid_record(rec):
                    self.stats["bad_records"] += 1
                    LOG.warning("CanHub: malformed record from %s, disconnecting it",
                                client.name)
                    self._drop(client)
                    return
                self.stats["frames"] += 1
                for other in others:
                    self._queue(other, rec)
                self._notify(rec, recv_ns)
        finally:
            # one send per client for all the records of this read (a sensor's A and B
            # frames usually come in one read): syscalls, not Python, were the hub's cost
            for other in others:
                if other.outbuf and not other.want_write:
                    self._flush(other)

    def _notify(self, rec: bytes, recv_ns: int) -> None:
        """Hand one frame to ``on_frame``, if any (its failures are counted, never raised)."""
        if self._on_frame is not None:
            try:
                self._on_frame(unpack_frame(rec, channel=self.address), recv_ns)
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
        with self._changed:
            self._changed.notify_all()


class LoopbackBus(can.BusABC):
    """python-can client of a :class:`CanHub` (interface ``forcerig_loopback``).

    ``channel`` is the hub address ``"127.0.0.1:PORT"``; any other host is refused so
    that bus traffic stays on this machine. Received messages carry the receiver's
    ``time.time()`` as timestamp (as SocketCAN stamps on reception); frames this bus
    sends are not echoed back to it.
    """

    def __init__(
        self,
        channel: str,
        can_filters: can.typechecking.CanFilters | None = None,
        connect_timeout: float = 5.0,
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
        self.channel_info = f"forcerig loopback CAN {channel}"
        self._channel = str(channel)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame to the hub (all other clients get it).

        ``timeout`` bounds the wait for socket buffer space before the record starts; once
        a record has started it is always completed, since a partial record would
        corrupt the stream. Raises LoopbackBusError (a can.CanOperationError too).
        """
        self._send_record(pack_frame(msg), timeout)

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
        """Send frames back to back in one write (the hub relays them in one read too)."""
        record = b"".join(pack_frame(m) for m in msgs)
        self._send_record(record, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """One frame from the hub, waiting up to ``timeout`` s (None = forever)."""
        with self._recv_lock:
            return self._recv_locked(timeout)

    def _recv_locked(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while len(self._rbuf) < RECORD.size:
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
            self._rbuf += chunk
        rec = bytes(self._rbuf[: RECORD.size])
        del self._rbuf[: RECORD.size]
        try:
            msg = unpack_frame(rec, channel=self._channel)
        except ValueError as exc:
            raise LoopbackBusError(f"CAN hub {self._channel} sent a bad record: {exc}") from exc
        msg.timestamp = time.time()
        return msg, False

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


def _wait_writable(sock: socket.socket, timeout: float | None) -> None:
    with selectors.DefaultSelector() as sel:
        sel.register(sock, selectors.EVENT_WRITE)
        sel.select(timeout)
