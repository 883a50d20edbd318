"""Which CAN bus to use, chosen by a string.

A CAN spec is ``KIND:CHANNEL``:

- ``socketcan:IFACE`` — Linux SocketCAN (vcan0 in the emulated-VM test tier),
- ``loopback:127.0.0.1:PORT`` — the rig's TCP CanHub (bus.can.canloop), for kernels
  without SocketCAN, such as this machine's,
- ``virtual:NAME`` — python-can's in-process virtual bus (unit tests).

``auto`` picks ``socketcan:vcan0`` when vcan0 is up, else the rig's hub; bare
``loopback`` means the rig's hub. :func:`resolve_can_spec` turns the user's string into
an explicit spec (validated, ConfigError naming the allowed forms), :func:`open_can`
opens it. Backends are imported only when used, from a table like python-can's
``BACKENDS``, so importing this module loads no CAN driver.
"""

from __future__ import annotations

import importlib
import re
import select
import socket
import time
from pathlib import Path
from typing import Any, Final, NamedTuple

import can

from forcerig.errors import BusError, ConfigError

__all__ = [
    "ALLOWED_FORMS", "BACKENDS", "CanInput", "Frame", "deepen_receive_buffer", "open_can",
    "resolve_can_spec", "vcan_available",
]

#: Spec kind -> (module, class) of the python-can bus, imported lazily by open_can.
BACKENDS: Final[dict[str, tuple[str, str]]] = {
    "socketcan": ("can.interfaces.socketcan", "SocketcanBus"),
    "loopback": ("forcerig.bus.can.canloop", "LoopbackBus"),
    "virtual": ("can.interfaces.virtual", "VirtualBus"),
    # the inproc transport's own bus (bus.runtime.inproc): not a user's choice (resolve_can_spec)
    "inproc": ("forcerig.bus.runtime.inproc", "InprocCanBus"),
}

ALLOWED_FORMS: Final = "'auto', 'socketcan:IFACE', 'loopback:127.0.0.1:PORT', 'virtual:NAME'"

_ARPHRD_CAN: Final = 280  # /sys/class/net/*/type of a CAN interface
_IFF_UP: Final = 0x1
_IFACE_RE: Final = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")  # IFNAMSIZ - 1, no '/' or ':'


def vcan_available(name: str = "vcan0") -> bool:
    """True if this kernel has SocketCAN and CAN interface ``name`` exists and is up.

    Never raises. Checks that an AF_CAN raw socket can be created (errno 97 on kernels
    without CAN) and that /sys/class/net/NAME is a CAN device with IFF_UP set (operstate
    of a vcan reads "unknown" even when up, so the flags are used).
    """
    if not _IFACE_RE.match(name or ""):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
        sysdir = Path("/sys/class/net") / name
        if int((sysdir / "type").read_text().strip()) != _ARPHRD_CAN:
            return False
        return bool(int((sysdir / "flags").read_text().strip(), 16) & _IFF_UP)
    except (AttributeError, OSError, ValueError):
        return False


def _bad(spec: str, why: str) -> ConfigError:
    return ConfigError(f"bad CAN spec {spec!r}: {why}; allowed: {ALLOWED_FORMS}")


def _check_loopback(spec: str, address: str) -> str:
    from forcerig.bus.can.canloop import parse_loopback_address  # lazy, like the backends

    try:
        host, port = parse_loopback_address(address)
    except BusError as exc:
        raise _bad(spec, str(exc)) from None
    return f"loopback:{host}:{port}"


def resolve_can_spec(spec: str, hub_address: str | None) -> str:
    """The explicit, validated spec for ``spec``; ConfigError if it is malformed.

    ``hub_address`` ("127.0.0.1:PORT") is the rig's CanHub, used by ``auto`` when vcan0 is
    not up and by bare ``loopback``. Explicit specs are checked for form only; whether
    the interface or hub exists is open_can's business.
    """
    s = str(spec).strip()
    if s == "auto":
        if vcan_available("vcan0"):
            return "socketcan:vcan0"
        if hub_address:
            return _check_loopback(f"auto -> loopback:{hub_address}", hub_address)
        raise ConfigError(
            f"CAN spec 'auto': vcan0 is not available and no loopback hub address was given; "
            f"start a CanHub or pass one of {ALLOWED_FORMS}"
        )
    kind, sep, channel = s.partition(":")
    if kind == "loopback" and not sep:
        if not hub_address:
            raise _bad(s, "bare 'loopback' needs the rig's hub address")
        return _check_loopback(s, hub_address)
    if not sep or kind not in BACKENDS or kind == "inproc":
        raise _bad(s, f"unknown kind {kind!r}" + (" (inproc is the bus of the inproc "
                                                   "transport, in its one process)"
                                                   if kind == "inproc" else ""))
    if kind == "socketcan":
        if not _IFACE_RE.match(channel):
            raise _bad(s, "IFACE must be an interface name of 1-15 characters")
        return s
    if kind == "loopback":
        return _check_loopback(s, channel)
    if not channel:
        raise _bad(s, "virtual needs a channel NAME")
    return s


def open_can(spec: str, **kwargs: Any) -> can.BusABC:
    """Open the python-can bus of a resolved spec; BusError (naming the spec) on failure.

    ``kwargs`` go to the backend, python-can's options as for any bus (e.g.
    ``receive_own_messages``, ``fd=True`` for CAN FD on socketcan and loopback,
    ``can_filters``). A loopback bus opens in direct mode (``bus.can.canloop``: no relay
    wakes per frame) unless ``direct=False`` is given.
    """
    kind, sep, channel = str(spec).partition(":")
    if not sep or kind not in BACKENDS or not channel:
        raise BusError(f"cannot open CAN bus {spec!r}: not a resolved spec ({ALLOWED_FORMS})")
    module_name, class_name = BACKENDS[kind]
    if kind == "loopback":  # the rig's own buses send to each other, not through the hub
        kwargs.setdefault("direct", True)
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
        return cls(channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, AttributeError) as exc:
        raise BusError(f"cannot open CAN bus {spec!r}: {exc}") from exc


#: Bytes of receive buffer a node that drains its bus once per step asks for (a
#: SocketCAN frame takes ~1 KB of it: ~200 frames with Linux's default, 0.1 s of the
#: sensor's 2 kHz of frames; this holds seconds of them)
RECEIVE_BUFFER: Final = 4 << 20


def deepen_receive_buffer(bus: can.BusABC, nbytes: int = RECEIVE_BUFFER) -> int:
    """Give a bus's socket a receive buffer of ``nbytes`` where it has one (SocketCAN);
    returns the size the kernel then reports (0: no socket of its own to deepen).

    A loop that takes its frames once per step leaves them in the kernel meanwhile; a
    stalled loop must not make the kernel drop what a reader thread would have taken.
    As root SO_RCVBUFFORCE passes ``net.core.rmem_max``; otherwise the kernel caps it.
    """
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket) or sock.family != getattr(socket, "AF_CAN", -1):
        return 0
    for opt in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, nbytes)
            break
        except OSError:
            continue
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


class Frame(NamedTuple):
    """A received CAN frame: what a reader of the bus's data needs, lighter than a
    can.Message (which it duck-types for reading: the same attribute names).

    :meth:`CanInput.drain_frames` makes them straight from the loopback hub's records:
    python-can's recv machinery and a can.Message per frame were most of the controller's
    CAN cost (~45 us a sample at 1 kHz, cProfile).
    """

    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    is_error_frame: bool
    dlc: int
    data: bytes
    timestamp: float = 0.0  # bus time, s since the epoch (0.0: unknown)
    is_fd: bool = False


class CanInput:
    """The frames of a bus as a loop takes them, on the loop's own thread.

    The sensor (commands) and the lockstep controller (samples) read their bus this way,
    at the point of their loop that needs the frames: no reader thread, no lock, no GIL
    hand-over per frame (the realtime controller drains it each time a state arrives).
    Read errors are counted in ``errors`` and never end the loop.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.errors = 0
        # drain's probe: a poll of the bus's socket (one syscall, ~1 us) before python-can's
        # recv machinery (~10 us even when nothing is there): the sensor drains its bus for
        # commands every sample, and almost always finds none
        self._poll: select.poll | None = None
        try:
            fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError, ValueError):
            fd = -1
        if isinstance(fd, int) and fd >= 0:
            self._poll = select.poll()
            self._poll.register(fd, select.POLLIN)
        self._buffered = getattr(bus, "buffered", None)  # the loopback bus's own buffer
        # SocketCAN stamps each frame as the kernel received it (python-can's timestamp)
        sock = getattr(bus, "socket", None)
        self._kernel_stamps = isinstance(sock, socket.socket) and \
            sock.family == getattr(socket, "AF_CAN", -1)
        self._records = getattr(bus, "recv_records", None)  # its frames in bulk, raw

    def recv(self, timeout: float) -> tuple[can.Message, int] | None:
        """The next frame and its arrival time (monotonic ns), waiting up to ``timeout`` s:
        on SocketCAN the kernel's receive stamp (python-can's ``timestamp``), elsewhere
        when it was read."""
        try:
            msg = self.bus.recv(timeout=timeout)
        except (can.CanError, OSError, ValueError):
            self.errors += 1
            time.sleep(min(timeout, 0.01))  # a closed bus raises at once: do not spin
            return None
        if msg is None:
            return None
        now = time.monotonic_ns()
        if self._kernel_stamps and msg.timestamp:
            kernel = round(msg.timestamp * 1e9) - (time.time_ns() - now)
            if 0 <= now - kernel < 10_000_000_000:  # a plausible stamp: the kernel's own
                return msg, kernel
        return msg, now

    def drain_frames(self, limit: int = 256) -> list[tuple[Frame, int]]:
        """Like :meth:`drain`, as :class:`Frame` s: on the loopback hub straight from its
        records (no python-can recv, no can.Message), on other buses from python-can's."""
        raw = self._records
        if raw is None:
            return [(_frame_of(m), t) for m, t in self.drain(limit)]
        arrived: list[int] = []
        try:
            got = raw(limit, arrived)
        except (can.CanError, OSError, ValueError):
            self.errors += 1
            return []
        now = time.monotonic_ns()
        if len(arrived) != len(got):
            arrived = [0] * len(got)
        return [(Frame(aid, bool(fl & _F_EXT), bool(fl & _F_RTR), bool(fl & _F_ERR), n, data,
                       ts / 1e9, bool(fl & _F_FD)), a or now)
                for (ts, aid, fl, n, data), a in zip(got, arrived, strict=True)]

    def drain(self, limit: int = 256) -> list[tuple[can.Message, int]]:
        """Every frame already received (at most ``limit``), without waiting."""
        if self._poll is not None and not (self._buffered and self._buffered()):
            try:
                if not self._poll.poll(0):
                    return []
            except (OSError, ValueError):  # a closed bus: recv below says so and counts it
                pass
        out = []
        for _ in range(limit):
            got = self.recv(0.0)
            if got is None:
                break
            out.append(got)
        return out


# the loopback hub's record flags (bus.can.canloop's FLAG_*), read by drain_frames
_F_EXT, _F_RTR, _F_ERR, _F_FD = 0x01, 0x02, 0x04, 0x08


def _frame_of(msg: can.Message) -> Frame:
    return Frame(int(msg.arbitration_id), bool(msg.is_extended_id), bool(msg.is_remote_frame),
                 bool(msg.is_error_frame), int(msg.dlc), bytes(msg.data or b""),
                 float(msg.timestamp or 0.0), bool(msg.is_fd))
