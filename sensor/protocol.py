"""The F/T sensor's CAN protocol, read from its contract ``ft_sensor.dbc``.

The DBC file is the single source of the layout: identifiers, byte positions, signedness
and scales are all read from it here with cantools (the standard reader of DBC files), so
the sensor, the controller, the recorder and any CAN tool (``cantools decode``,
SavvyCAN, candump + a DBC) agree by construction. At import the module checks that
the DBC still has the shape this code relies on (16-bit signed little-endian wrench
signals at zero offset, one scale for forces and one for torques, 8-bit status and
counter) and raises ProtocolError if it does not.

The protocol (ATI Net F/T CAN style, base id 0x1B0, 11-bit ids):

- ``FT_CMD`` (base+0, host -> sensor): byte 0 the command code, bytes 1-7 zero.
- ``FT_DATA_A`` (base+5): Fx, Tx, Fy, Ty as int16 counts.
- ``FT_DATA_B`` (base+6): Fz, Tz, status byte, sample counter (mod 256).

A sample is always sent as A then B. Wrench vectors in this package are ordered
[Tx, Ty, Tz, Fx, Fy, Fz] ([torque N m; force N], sensor frame S) as in bus.wire.schema.

Speed: the data frames are packed and unpacked on the hot path with ``struct`` layouts
*derived from the DBC at import* (byte position, width and signedness of each signal),
and checked there against cantools on probe values, so the DBC stays the one contract.
Through cantools, ``encode_sample`` took ~30-70 us and a frame pair's decode ~10-20 us on
this machine (2 cores), two fifths of the sensor's CPU at 1 kHz; the struct layouts take
~2-3 us. Commands (rare) still go through cantools.
"""

from __future__ import annotations

import operator
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Final

import can
import cantools
import numpy as np
from cantools.database.can import Database, Message, Signal

from forcerig.errors import ProtocolError

__all__ = [
    "CMD_BIAS",
    "CMD_CLEAR_BIAS",
    "CMD_CODES",
    "CMD_RESET_COUNTER",
    "COUNTER_MODULO",
    "COUNTS_PER_FORCE",
    "COUNTS_PER_TORQUE",
    "COUNTS_SCALE",
    "DB",
    "DLC",
    "FORCE_SCALE",
    "FT_CMD_ID",
    "FT_DATA_A_ID",
    "FT_DATA_B_ID",
    "INT16_MAX",
    "INT16_MIN",
    "STATUS_FAULT",
    "STATUS_SATURATED",
    "STATUS_TARED",
    "TORQUE_SCALE",
    "WRENCH_SIGNALS",
    "FTReading",
    "FrameAssembler",
    "counts_to_wrench",
    "decode_command",
    "encode_command",
    "encode_sample",
    "wrench_to_counts",
]

DBC_RESOURCE: Final = "ft_sensor.dbc"
DBC_PATH: Final = Path(__file__).resolve().with_name(DBC_RESOURCE)  # the recorder attaches it


def _load_db() -> Database:
    """Load the DBC shipped inside the ``sensor`` package (works from a wheel too)."""
    text = resources.files(__package__ or "forcerig.sensor").joinpath(DBC_RESOURCE)\
        .read_text(encoding="utf-8")
    db = cantools.database.load_string(text, database_format="dbc")
    assert isinstance(db, Database)
    return db


#: The protocol contract, loaded once.
DB: Final[Database] = _load_db()

_CMD: Final[Message] = DB.get_message_by_name("FT_CMD")
_A: Final[Message] = DB.get_message_by_name("FT_DATA_A")
_B: Final[Message] = DB.get_message_by_name("FT_DATA_B")

FT_CMD_ID: Final[int] = _CMD.frame_id
FT_DATA_A_ID: Final[int] = _A.frame_id
FT_DATA_B_ID: Final[int] = _B.frame_id

#: Wrench components in vector order, as named in the DBC.
WRENCH_SIGNALS: Final = ("Tx", "Ty", "Tz", "Fx", "Fy", "Fz")


def _check(ok: bool, what: str) -> None:
    if not ok:
        raise ProtocolError(f"{DBC_RESOURCE} does not match sensor/protocol.py: {what}")


def _signal(name: str) -> Signal:
    for msg in (_A, _B):
        for sig in msg.signals:
            if sig.name == name:
                return sig
    raise ProtocolError(f"{DBC_RESOURCE}: no signal {name!r}")


def _common_scale(names: Sequence[str]) -> float:
    """The one scale shared by the int16 wrench signals ``names`` (checked)."""
    scales = set()
    for name in names:
        sig = _signal(name)
        _check(
            sig.length == 16 and sig.is_signed and sig.byte_order == "little_endian",
            f"{name} must be int16 little endian",
        )
        _check(sig.offset == 0, f"{name} must have offset 0")
        _check(sig.start % 8 == 0, f"{name} must be byte aligned")
        scales.add(float(sig.scale))
    _check(len(scales) == 1, f"{names} must share one scale, got {sorted(scales)}")
    return scales.pop()


def _check_layout() -> None:
    """Fail at import if the DBC lost a property the code below depends on."""
    for msg in (_CMD, _A, _B):
        _check(not msg.is_extended_frame, f"{msg.name} must use an 11-bit id")
        _check(msg.length == 8, f"{msg.name} must have DLC 8")
        _check(not msg.is_multiplexed(), f"{msg.name} must not be multiplexed")
    _check({s.name for s in _A.signals} == {"Fx", "Tx", "Fy", "Ty"}, "FT_DATA_A signals")
    _check(
        {s.name for s in _B.signals} == {"Fz", "Tz", "FT_Status", "FT_Counter"},
        "FT_DATA_B signals",
    )
    for name, msg in (("FT_Status", _B), ("FT_Counter", _B), ("FT_CMD_Code", _CMD)):
        sig = msg.get_signal_by_name(name)
        _check(sig.length == 8 and not sig.is_signed, f"{name} must be uint8")
        _check(sig.scale == 1 and sig.offset == 0, f"{name} must be unscaled")


_check_layout()

#: Physical units per count, from the DBC: N per count and N m per count.
FORCE_SCALE: Final[float] = _common_scale(("Fx", "Fy", "Fz"))
TORQUE_SCALE: Final[float] = _common_scale(("Tx", "Ty", "Tz"))
#: Counts per unit (the figure an F/T calibration sheet gives): 64 /N and 1000 /(N m).
COUNTS_PER_FORCE: Final[float] = 1.0 / FORCE_SCALE
COUNTS_PER_TORQUE: Final[float] = 1.0 / TORQUE_SCALE
#: Per-component scale in wrench order: wrench = counts * COUNTS_SCALE.
COUNTS_SCALE: Final[np.ndarray] = np.array([TORQUE_SCALE] * 3 + [FORCE_SCALE] * 3)
COUNTS_SCALE.setflags(write=False)

DLC: Final[int] = 8
INT16_MIN: Final[int] = -32768
INT16_MAX: Final[int] = 32767
COUNTER_MODULO: Final[int] = 1 << _B.get_signal_by_name("FT_Counter").length  # 256

# Command codes from the DBC's value table (VAL_ FT_CMD_Code).
_CHOICES = {
    str(v): int(k) for k, v in (_CMD.get_signal_by_name("FT_CMD_Code").choices or {}).items()
}
_check(set(_CHOICES) == {"BIAS", "CLEAR_BIAS", "RESET_COUNTER"}, "FT_CMD_Code value table")
CMD_BIAS: Final[int] = _CHOICES["BIAS"]  # 0x01: tare
CMD_CLEAR_BIAS: Final[int] = _CHOICES["CLEAR_BIAS"]  # 0x02: clear tare
CMD_RESET_COUNTER: Final[int] = _CHOICES["RESET_COUNTER"]  # 0x03: counter back to 0
CMD_CODES: Final[frozenset[int]] = frozenset(_CHOICES.values())

# Status bits (documented in the DBC comment of FT_Status; a bit field has no DBC type).
STATUS_SATURATED: Final[int] = 0x01
STATUS_FAULT: Final[int] = 0x02
STATUS_TARED: Final[int] = 0x04

_IDX = {name: i for i, name in enumerate(WRENCH_SIGNALS)}


def _layout(message: Message) -> tuple[struct.Struct, tuple[str, ...]]:
    """A little-endian struct for ``message`` from its DBC signals (byte-aligned, in order
    of start bit, gaps as padding), and the signal names in field order."""
    fmt, names, pos = "<", [], 0
    for sig in sorted(message.signals, key=lambda g: g.start):
        _check(sig.start % 8 == 0 and sig.length in (8, 16) and sig.start // 8 >= pos,
               f"{message.name}.{sig.name} must be a byte-aligned 8/16-bit field")
        if sig.start // 8 > pos:
            fmt += f"{sig.start // 8 - pos}x"
        code = {8: "b", 16: "h"}[sig.length]
        fmt += code if sig.is_signed else code.upper()
        names.append(sig.name)
        pos = (sig.start + sig.length) // 8
    fmt += f"{message.length - pos}x" if message.length > pos else ""
    return struct.Struct(fmt), tuple(names)


_A_STRUCT, _A_FIELDS = _layout(_A)
_B_STRUCT, _B_FIELDS = _layout(_B)
# wrench index (or "FT_Status"/"FT_Counter") of each struct field, for pack and unpack
_A_IDX: Final = tuple(_IDX[n] for n in _A_FIELDS)
_B_IDX: Final = tuple(_IDX.get(n, -1) for n in _B_FIELDS)
# FrameAssembler's picks from an A frame's values followed by a B frame's
_AB: Final = (*_A_FIELDS, *_B_FIELDS)
_AB_WRENCH: Final = operator.itemgetter(*(_AB.index(n) for n in WRENCH_SIGNALS))
_B_COUNTER: Final = _B_FIELDS.index("FT_Counter")
_B_STATUS: Final = _B_FIELDS.index("FT_Status")
# encode_sample's picks from [Tx, Ty, Tz, Fx, Fy, Fz, status, counter] (one C call each)
_A_PICK: Final = operator.itemgetter(*_A_IDX)
_B_PICK: Final = operator.itemgetter(*(
    _IDX.get(n, 6 if n == "FT_Status" else 7) for n in _B_FIELDS))


def _check_struct_layout() -> None:
    """The struct layouts must give cantools' bytes and values (probe values per field)."""
    for msg, st, fields in ((_A, _A_STRUCT, _A_FIELDS), (_B, _B_STRUCT, _B_FIELDS)):
        for probe in (1, -2, 0x1234, -0x1234, 127):
            values = {n: (probe & 0xFF if msg.get_signal_by_name(n).length == 8 else probe)
                      for n in fields}
            data = st.pack(*(values[n] for n in fields))
            _check(data == bytes(msg.encode(values, scaling=False)),
                   f"{msg.name}: struct layout {st.format} differs from the DBC")


_check_struct_layout()


# ----------------------------------------------------------------------------- values


def counts_to_wrench(counts: Sequence[int] | np.ndarray) -> np.ndarray:
    """Counts [Tx, Ty, Tz, Fx, Fy, Fz] -> wrench (6,) float, [N m; N], using the DBC scales."""
    c = np.asarray(counts, dtype=float)
    if c.shape != (6,):
        raise ProtocolError(f"counts must have shape (6,), got {c.shape}")
    return c * COUNTS_SCALE


def wrench_to_counts(wrench: Sequence[float] | np.ndarray) -> tuple[np.ndarray, bool]:
    """Wrench (6,) [N m; N] -> (int16 counts as np.int64 (6,), saturated).

    Rounds to the nearest count (ties to even, np.rint) and clips to the int16 range;
    ``saturated`` is True if any component was clipped. Non-finite input raises
    ProtocolError: it has no encoding (the sensor model sets the fault bit instead).
    """
    w = np.asarray(wrench, dtype=float)
    if w.shape != (6,):
        raise ProtocolError(f"wrench must have shape (6,), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ProtocolError(f"wrench must be finite, got {w.tolist()}")
    raw = np.rint(w / COUNTS_SCALE)
    clipped = np.clip(raw, INT16_MIN, INT16_MAX)
    return clipped.astype(np.int64), bool(np.any(clipped != raw))


# ----------------------------------------------------------------------------- frames


def _frame(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id, data=data, dlc=len(data), is_extended_id=False
    )


def encode_sample(
    counts: Sequence[int] | np.ndarray, status: int, counter: int
) -> tuple[can.Message, can.Message]:
    """The two frames (FT_DATA_A, FT_DATA_B) of one sample; send them in this order.

    ``counts`` is [Tx, Ty, Tz, Fx, Fy, Fz] in int16 counts, ``status`` the status byte,
    ``counter`` the sample index: any non-negative int, sent modulo 256, so the caller
    may pass its unwrapped sample index. Out-of-range values raise ProtocolError rather
    than being wrapped silently into a different reading.
    """
    if len(counts) != 6:
        raise ProtocolError(f"counts must have 6 components, got {len(counts)}")
    c = counts.tolist() if isinstance(counts, np.ndarray) else [int(x) for x in counts]
    if min(c) < INT16_MIN or max(c) > INT16_MAX:
        raise ProtocolError(f"counts must be int16, got {c}")
    if not 0 <= int(status) <= 0xFF:
        raise ProtocolError(f"status must be a byte, got {status}")
    if int(counter) < 0:
        raise ProtocolError(f"counter must be >= 0, got {counter}")
    c.append(int(status))
    c.append(int(counter) % COUNTER_MODULO)
    data_a = _A_STRUCT.pack(*_A_PICK(c))
    data_b = _B_STRUCT.pack(*_B_PICK(c))
    return _frame(FT_DATA_A_ID, data_a), _frame(FT_DATA_B_ID, data_b)


def encode_command(code: int) -> can.Message:
    """The FT_CMD frame for ``code`` (CMD_BIAS, CMD_CLEAR_BIAS or CMD_RESET_COUNTER)."""
    if code not in CMD_CODES:
        raise ProtocolError(f"unknown F/T command code {code!r}; allowed: {sorted(CMD_CODES)}")
    return _frame(FT_CMD_ID, _CMD.encode({"FT_CMD_Code": int(code)}, scaling=False))


def decode_command(msg: can.Message) -> int | None:
    """The command code of a well-formed FT_CMD frame, else None (never raises).

    None means "not a valid command": another id, an extended id, a remote/error frame,
    a DLC other than 8 or an unknown code. A sensor loop that wants to count bad
    commands checks ``msg.arbitration_id == FT_CMD_ID`` for the None case. Reserved
    bytes are ignored, as firmware usually does.
    """
    if not _is_data_frame(msg, FT_CMD_ID):
        return None
    code = msg.data[0]
    return code if code in CMD_CODES else None


def _is_data_frame(msg: can.Message, arbitration_id: int) -> bool:
    """An 11-bit data frame with this id and 8 data bytes."""
    return (
        msg.arbitration_id == arbitration_id
        and not msg.is_extended_id
        and not msg.is_remote_frame
        and not msg.is_error_frame
        and msg.dlc == DLC
        and len(msg.data) == DLC
    )


# ----------------------------------------------------------------------------- assembly


@dataclass(frozen=True, slots=True, eq=False)
class FTReading:
    """One F/T sample as the host decoded it from an A+B frame pair."""

    sample: int
    """Unwrapped sample index: strictly increasing over the readings of one assembler,
    congruent to ``counter`` mod 256 until the first counter_jump (see FrameAssembler)."""
    counter: int
    """The counter as sent, 0..255."""
    wrench_S: np.ndarray
    """(6,) read-only, [Tx, Ty, Tz, Fx, Fy, Fz] in N m and N, sensor frame."""
    status: int
    """The status byte as sent."""
    saturated: bool
    """Status bit 0: a component was clipped to the int16 range."""
    fault: bool
    """Status bit 1: the sensor had no valid measurement; do not use the wrench."""
    tared: bool
    """Status bit 2: the sensor is subtracting a bias (tare) offset."""
    recv_ns: int
    """Receive time of the sample's last frame (B), as passed to feed(), ns."""


_COUNTER_NAMES: Final = (
    "frames",  # every frame fed
    "samples",  # readings returned
    "malformed",  # known id but wrong DLC, remote or error frame
    "unknown_id",  # not one of this protocol's ids (or an extended id)
    "commands_seen",  # FT_CMD frames (another host's commands), not an error
    "unpaired",  # a B without an A before it, or an A followed by another A
    "lost",  # samples missing according to the counter
    "counter_jump",  # counter repeated or went backwards: resynchronised, reading dropped
)


class FrameAssembler:
    """Pairs FT_DATA_A + FT_DATA_B frames into :class:`FTReading`; never raises on traffic.

    Anything that is not a clean A-then-B pair in counter order is counted in
    :attr:`counters` and dropped, and assembly carries on with the next good frames:

    - ``malformed``: an A or B (or FT_CMD) id with a DLC other than 8, a remote frame or
      an error frame. A malformed A or B also discards a pending A, so frames are never
      paired across a broken one (the counter then reports the sample as lost).
    - ``unknown_id``: any other id; FT_CMD frames are counted as ``commands_seen``.
      Neither disturbs a pending A.
    - ``unpaired``: a B with no pending A, or an A that replaces a pending A.
    - ``lost``: the counter advanced by d in 2..127: d - 1 samples were lost; the reading
      is delivered. The first sample is taken as it comes.
    - ``counter_jump``: the counter repeated (d = 0) or went backwards (d >= 128, i.e. a
      jump larger than half the counter range is read as backwards): a duplicate or a
      restarted sensor. That reading is dropped and the counter resynchronises to it, so
      the next sample is delivered normally. ``sample`` stays strictly increasing across
      a resync (it continues from the last delivered index), so consumers can use it to
      tell new readings from old ones.

    A loss of a multiple of 256 consecutive samples is invisible to an 8-bit counter.
    """

    def __init__(self) -> None:
        self._counters = dict.fromkeys(_COUNTER_NAMES, 0)
        self._pending_a: tuple[int, ...] | None = None  # an A frame's raw values
        self._last_counter: int | None = None
        self._last_sample: int = -1

    @property
    def counters(self) -> dict[str, int]:
        """A copy of the traffic counters (names as in the class docstring)."""
        return dict(self._counters)

    def resync(self) -> None:
        """Accept the next sample's counter without counting a jump (e.g. after CMD_RESET_COUNTER).

        The unwrapped ``sample`` index continues from the last one delivered.
        """
        self._last_counter = None

    def feed(self, msg: can.Message, recv_ns: int) -> FTReading | None:
        """Take one frame seen on the bus; return a reading when it completes a sample."""
        c = self._counters
        c["frames"] += 1
        aid = msg.arbitration_id
        if msg.is_error_frame:
            c["malformed"] += 1
            return None
        if msg.is_extended_id or aid not in (FT_DATA_A_ID, FT_DATA_B_ID, FT_CMD_ID):
            c["unknown_id"] += 1
            return None
        if not _is_data_frame(msg, aid):
            c["malformed"] += 1
            if aid != FT_CMD_ID:
                self._pending_a = None
            return None
        if aid == FT_CMD_ID:
            c["commands_seen"] += 1
            return None
        if aid == FT_DATA_A_ID:
            if self._pending_a is not None:
                c["unpaired"] += 1
            self._pending_a = _A_STRUCT.unpack(bytes(msg.data))  # raw values, A's order
            return None
        # FT_DATA_B
        a = self._pending_a
        self._pending_a = None
        if a is None:
            c["unpaired"] += 1
            return None
        b = _B_STRUCT.unpack(bytes(msg.data))
        counter = b[_B_COUNTER]
        sample = self._advance(counter)
        if sample is None:
            return None
        counts = np.array(_AB_WRENCH(a + b), dtype=float)  # [Tx, Ty, Tz, Fx, Fy, Fz]
        return self._reading(sample, counter, counts, b[_B_STATUS], recv_ns)

    def _advance(self, counter: int) -> int | None:
        """Unwrap the counter; None (after counting) if the sample must be dropped."""
        last = self._last_counter
        self._last_counter = counter
        if last is None:
            # First sample, or after resync(): take it as it comes.
            sample = counter if self._last_sample < 0 else self._last_sample + 1
        else:
            d = (counter - last) % COUNTER_MODULO
            if d == 0 or d >= COUNTER_MODULO // 2:
                self._counters["counter_jump"] += 1
                # Resynchronised: the next counter + 1 continues at _last_sample + 1.
                return None
            self._counters["lost"] += d - 1
            sample = self._last_sample + d
        self._last_sample = sample
        self._counters["samples"] += 1
        return sample

    @staticmethod
    def _reading(
        sample: int, counter: int, counts: np.ndarray, status: int, recv_ns: int
    ) -> FTReading:
        wrench = counts * COUNTS_SCALE
        wrench.setflags(write=False)
        return FTReading(
            sample=sample,
            counter=counter,
            wrench_S=wrench,
            status=status,
            saturated=bool(status & STATUS_SATURATED),
            fault=bool(status & STATUS_FAULT),
            tared=bool(status & STATUS_TARED),
            recv_ns=int(recv_ns),
        )
