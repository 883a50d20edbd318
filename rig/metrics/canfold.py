"""The CAN check of a log, folded as the log is read: its frames decoded with the DBC and
held against the sensor's samples and the plant's truths, a batch at a time.

Held whole, this check was the largest part of a long run's analysis: the frames as
columns, the samples' and the truths' wrenches, and the joins' arrays at once (~0.5 GB of
a 20-minute realtime run's 1.1 GB). A :class:`CanFold` keeps instead what the figures
need: the decoder's counters, the bus-load counts, and one error row (measured minus
true) a sample; a reading waits only for its own sample, and a truth is kept for the
:data:`WINDOW` steps around it.

Its figures are those of the whole-log check (:func:`can_check_whole`, the reference)
exactly, whatever order the batches come in, as long as the joins are unambiguous: a
sample number or a truth step the log holds twice, or a partner that came more than
WINDOW messages from its own, makes :attr:`CanFold.exact` false, and the check is then
done whole (``analysis.can_check``).
"""

from __future__ import annotations

from array import array
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from forcerig.bus.can.canbus import Frame
from forcerig.bus.wire import schema
from forcerig.rig.metrics.figures import BusLoad, CanCheck
from forcerig.rig.metrics.logtable import Table
from forcerig.sensor import protocol
from forcerig.sensor.protocol import FrameAssembler

#: the fields of each topic the fold reads ("can" for the CAN topic)
TAKES: dict[str, frozenset[str]] = {
    "can": frozenset({"recv_ns", "arbitration_id", "is_extended_id", "dlc", "data",
                      "send_ns"}),
    schema.SAMPLE: frozenset({"sample", "step", "wrench_S"}),
    schema.TRUTH: frozenset({"step", "wrench_S"}),
}

WINDOW = 1 << 14  # messages a partner may come from its own (16 s at 1 kHz)
_KEY_LIMIT = 1 << 31  # a key outside [0, this) is not joined in a window: done whole


def can_frame_bits(dlc: int, extended: bool = False) -> tuple[int, int]:
    """Bits a classical CAN data frame occupies on the wire: (no stuffing, worst case).

    Standard (11-bit id) frame: SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, data 8*DLC,
    CRC 15, CRC and ACK delimiters and slot 3, EOF 7, interframe space 3 = 47 + 8*DLC;
    an extended (29-bit) frame adds 20. Bit stuffing (one bit after five equal ones)
    covers SOF..CRC, at most one stuff bit per 4 bits after the first.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"classical CAN DLC is 0..8, got {dlc}")
    base = 47 + 8 * dlc + (20 if extended else 0)
    stuffed_span = 34 + 8 * dlc + (20 if extended else 0)
    return base, base + (stuffed_span - 1) // 4


def _ints(col: Any, n: int, fill: int) -> np.ndarray:
    """A field of a batch of frames as int64, ``fill`` where a frame has none (the column
    missing: every frame)."""
    if col is None:
        return np.full(n, fill, dtype=np.int64)
    if isinstance(col, np.ndarray):
        return col.astype(np.int64)
    return np.asarray([fill if v is None else v for v in col], dtype=np.int64)


class FrameCounts:
    """What the bus load of the recorded frames needs, counted a batch at a time: the
    frames by (DLC, extended), the FT_DATA_B ones, and the spans of their stamps."""

    def __init__(self) -> None:
        self.n = 0
        self.data_b = 0  # FT_DATA_B frames: one a sample
        self.data_ab = 0  # FT_DATA_A and FT_DATA_B frames: those the sensor counts as sent
        self.kinds = np.zeros(18, dtype=np.int64)  # by 2 * min(dlc, 8) + extended
        self.dlc_min: int | None = None
        self.all_sent = True  # every frame has a send stamp (nonzero)
        self.sent: tuple[int, int] | None = None  # (min, max) of the send stamps
        self.recv: tuple[int, int] | None = None  # (min, max) of the recorder's stamps

    def add(self, cols: Mapping[str, Any], n: int) -> None:
        """A batch of frames, as columns (a field a frame lacks: None, or no column)."""
        if not n:
            return
        self.n += n
        ids = _ints(cols.get("arbitration_id"), n, -1)
        self.data_b += int(np.count_nonzero(ids == protocol.FT_DATA_B_ID))
        self.data_ab += int(np.isin(ids, (protocol.FT_DATA_A_ID, protocol.FT_DATA_B_ID)).sum())
        sent = _ints(cols.get("send_ns"), n, 0)
        self.all_sent = self.all_sent and bool(np.all(sent != 0))
        self.sent = _span(self.sent, sent)
        self.recv = _span(self.recv, _ints(cols.get("recv_ns"), n, 0))
        dlc = np.minimum(_ints(cols.get("dlc"), n, 0), 8)
        low = int(dlc.min())
        self.dlc_min = low if self.dlc_min is None else min(self.dlc_min, low)
        if low >= 0:  # a negative one is refused by load(), with the DLC it was given
            ext = _ints(cols.get("is_extended_id"), n, 0).astype(bool)
            self.kinds += np.bincount(2 * dlc + ext, minlength=18)

    def load(self, bitrate: float, sample_rate_hz: float | None = None,
             lockstep: bool = False) -> BusLoad | None:
        """The share of the bus's time the frames took, at ``bitrate`` bit/s: see
        ``analysis.bus_load``, whose figure this is."""
        if self.n < 2 or not bitrate > 0:
            return None
        rate_span = 0.0
        if sample_rate_hz is not None and sample_rate_hz > 0:
            rate_span = self.data_b / sample_rate_hz
        if lockstep and rate_span > 0:
            span_s, base = rate_span, "sample_rate"
        elif self.all_sent and self.sent is not None:
            span_s, base = (self.sent[1] - self.sent[0]) / 1e9, "send_ns"
        elif rate_span > 0:
            span_s, base = rate_span, "sample_rate"
        else:
            lo_ns, hi_ns = self.recv or (0, 0)
            span_s, base = (hi_ns - lo_ns) / 1e9, "recv_ns"
        if span_s <= 0:
            return None
        if self.dlc_min is not None and self.dlc_min < 0:
            can_frame_bits(self.dlc_min)  # refused, with the DLC it was given
        lo = hi = 0
        for kind, count in enumerate(self.kinds.tolist()):
            if count:
                a, b = can_frame_bits(kind // 2, bool(kind % 2))
                lo, hi = lo + a * count, hi + b * count
        return BusLoad(bitrate=bitrate, span_s=span_s, time_base=base,
                       frames_per_s=self.n / span_s,
                       load_min=lo / bitrate / span_s, load_max=hi / bitrate / span_s)


def _array(col: Any, dtype: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    """A batch's column as an array of ``shape``; None if it is not one (a value missing,
    a list of another length)."""
    try:
        a = np.asarray(col, dtype=dtype)
    except (TypeError, ValueError):
        return None
    return a if a.shape == shape else None


def _span(old: tuple[int, int] | None, v: np.ndarray) -> tuple[int, int]:
    lo, hi = int(v.min()), int(v.max())
    return (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))


def frame_columns(frames: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Recorded frames (a Table or dicts) as the columns a batch of them is."""
    if isinstance(frames, Table):
        return dict(frames.cols)
    return {k: [f.get(k) for f in frames] for k in TAKES["can"]}


def frame_data(col: Any, n: int) -> Iterator[bytes]:
    """The data bytes of each frame of a batch (a numpy column cut once, all at once)."""
    if isinstance(col, np.ndarray) and col.size and 0 <= col.min() and col.max() <= 255:
        width = col.shape[1]
        blob = col.astype(np.uint8).tobytes()
        return (blob[i:i + width] for i in range(0, len(blob), width))
    return (bytes(v) for v in (col if col is not None else [b""] * n))


def decode(asm: FrameAssembler, cols: Mapping[str, Any], n: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """A batch of frames through the DBC's assembler: the readings it completed, as
    (samples, wrenches (k, 6))."""
    ids_, ext, dlc, recv = (_ints(cols.get(k), n, 0).tolist() for k in (
        "arbitration_id", "is_extended_id", "dlc", "recv_ns"))
    data = frame_data(cols.get("data"), n)
    feed = asm.feed
    samples, wrenches = array("q"), array("d")  # 8 bytes a number, not an object
    for i in range(n):
        # a Frame reads as the can.Message it duck-types (bus.can.canbus), at a fraction of
        # its cost
        r = feed(Frame(ids_[i], bool(ext[i]), False, False, dlc[i], next(data)), recv[i])  # type: ignore[arg-type]
        if r is not None:
            samples.append(r.sample)
            wrenches.frombytes(np.asarray(r.wrench_S, np.float64).tobytes())
    return (np.frombuffer(samples, dtype=np.int64),
            np.frombuffer(wrenches, dtype=np.float64).reshape(-1, 6))


def check(topic: str, counts: FrameCounts, asm: FrameAssembler, readings: int,
          mismatch: int, err: np.ndarray, stats: Mapping[str, schema.Stats],
          bitrate: float, sample_rate_hz: float, lockstep: bool) -> CanCheck:
    """The check's figures from what was counted and joined (the fold's or the whole
    check's): the frames, the readings, those unlike the sent wrench, the errors."""
    # every frame the sensor says it put on the bus must be in the log: the CAN records
    # carry no sequence of the sender's, so the sensor's final count is the check
    sensor = stats.get("sensor")
    sent_frames = sensor.counters.get("can_frames_sent") if sensor else None
    recorded = counts.data_ab
    return CanCheck(
        topic=topic, frames=counts.n, sensor_frames_sent=sent_frames,
        sensor_frames_recorded=recorded,
        missing_from_log=None if sent_frames is None else max(sent_frames - recorded, 0),
        samples_decoded=readings, decoded_differs_from_sent=mismatch,
        decoder=dict(asm.counters),
        bus_load=counts.load(bitrate, sample_rate_hz, lockstep=lockstep),
        measured_minus_true_mean=err.mean(axis=0).round(5).tolist() if len(err) else None,
        measured_minus_true_std=err.std(axis=0).round(5).tolist() if len(err) else None)


class _Seen:
    """Which keys came, one byte a key: so that a key that came twice, or a partner that
    came and left the window, is known."""

    def __init__(self) -> None:
        self.seen = np.zeros(1 << 12, dtype=bool)
        self.n = 0

    def add(self, keys: np.ndarray) -> bool:
        """Mark ``keys``; False if one of them came before (or twice among them)."""
        if not keys.size:
            return True
        top = int(keys.max())
        if top >= len(self.seen):
            grown = np.zeros(max(top + 1, 2 * len(self.seen)), dtype=bool)
            grown[:len(self.seen)] = self.seen
            self.seen = grown
        self.n += keys.size
        fresh = not self.seen[keys].any() and np.unique(keys).size == keys.size
        self.seen[keys] = True
        return fresh

    def has(self, keys: np.ndarray) -> np.ndarray:
        inside = keys < len(self.seen)
        out = np.zeros(keys.size, dtype=bool)
        out[inside] = self.seen[keys[inside]]
        return out


class _Ring:
    """Rows by key, in slot ``key % WINDOW``: a later key in a slot takes it over."""

    def __init__(self, width: int) -> None:
        self.keys = np.full(WINDOW, -1, dtype=np.int64)
        self.rows = np.zeros((WINDOW, width))
        self.extra = np.zeros(WINDOW, dtype=np.int64)  # one int a row (a place, a step)

    def put(self, keys: np.ndarray, extra: np.ndarray, rows: np.ndarray) -> bool:
        """Place rows; False if two of them want one slot (the batch spans the window)."""
        slots = keys % WINDOW
        if np.unique(slots).size != slots.size:
            return False
        self.keys[slots], self.extra[slots], self.rows[slots] = keys, extra, rows
        return True

    def find(self, keys: np.ndarray, remove: bool = False
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(held, their ints, their rows): whether each of ``keys`` is held, and the held
        ones' values; those are then let go if ``remove``."""
        slots = keys % WINDOW
        hit = self.keys[slots] == keys
        slots = slots[hit]
        extra, rows = self.extra[slots], self.rows[slots]
        if remove:
            self.keys[slots] = -1
        return hit, extra, rows


class CanFold:
    """The CAN check of a log from batches of its CAN frames, samples and truths, in any
    interleaving (see the module's doc); :meth:`result` gives its :class:`CanCheck`."""

    def __init__(self) -> None:
        self.topic = ""
        self.asm = FrameAssembler()
        self.counts = FrameCounts()
        self.readings = 0  # decoded samples
        self.mismatch = 0  # readings whose wrench is not the sample's
        self.exact = True  # False: the joins were ambiguous here; check the log whole
        self._seen = {k: _Seen() for k in ("reading", "sample", "truth")}
        self._readings = _Ring(6)  # waiting for their samples: by sample, (place, wrench)
        self._samples = _Ring(6)  # waiting for their readings: by sample, (step, wrench)
        self._truths = _Ring(6)  # the latest truths: by step, (-, wrench)
        #: readings with their samples, waiting for their truths: (place, step, wrench)
        self._pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        #: decoded - true, a row (6 numbers) a reading that has both, and its place among
        #: the readings: grown in place, not joined from batches at the end
        self._err, self._err_at = array("d"), array("q")
        self._err_ordered = True  # the rows came in the readings' order (the rule)

    # -- batches --------------------------------------------------------------------
    def frames(self, cols: Mapping[str, Any], n: int) -> None:
        """A batch of the CAN topic's frames, in the log's order."""
        self.counts.add(cols, n)
        keys, got = decode(self.asm, cols, n)
        if keys.size:
            places = np.arange(self.readings, self.readings + keys.size, dtype=np.int64)
            self.readings += keys.size
            self._readings_in(keys, places, got)

    def samples(self, cols: Mapping[str, Any], n: int) -> None:
        """A batch of the sensor's samples (sample, step, wrench_S)."""
        keys = self._keys(cols.get("sample"), n, "sample")
        if keys is None:
            return
        steps = _array(cols.get("step"), np.int64, (n,))
        sent = _array(cols.get("wrench_S"), np.float64, (n, 6))
        if steps is None or sent is None:
            self.exact = False
            return
        hit, places, got = self._meet(keys, steps, sent, self._samples, self._readings,
                                      "reading")
        self._paired(places, steps[hit], got, sent[hit])

    def truths(self, cols: Mapping[str, Any], n: int) -> None:
        """A batch of the plant's truths (step, wrench_S)."""
        keys = self._keys(cols.get("step"), n, "truth")
        if keys is None:
            return
        true = _array(cols.get("wrench_S"), np.float64, (n, 6))
        if true is None:
            self.exact = False
            return
        if not self._truths.put(keys, keys, true):
            self.exact = False
        if self._pairs:  # pairs that came first: their truths may be here
            places, steps, got = (np.concatenate(c) for c in zip(*self._pairs, strict=True))
            self._pairs = []
            self._with_truths(places, steps, got)

    # -- joins ----------------------------------------------------------------------
    def _keys(self, col: Any, n: int, side: str) -> np.ndarray | None:
        """A batch's keys, marked as seen; None (and the fold not exact) for keys no
        window holds."""
        if not n:
            return None
        keys = _array(col, np.int64, (n,))
        if keys is None:
            self.exact = False  # a message without its key (a fallen-back topic's dicts)
            return None
        if (int(keys.min()) < 0 or int(keys.max()) >= _KEY_LIMIT
                          or int(keys.max()) > 4 * (self._seen[side].n + keys.size) + WINDOW):
            self.exact = False  # keys a window does not hold: the check is done whole
            return None
        if not self._seen[side].add(keys):  # a key twice: the last would win, whole
            self.exact = False
        return keys

    def _readings_in(self, keys: np.ndarray, places: np.ndarray, got: np.ndarray) -> None:
        keys = self._keys(keys, keys.size, "reading")  # strictly increasing: the assembler's
        if keys is None:
            return
        hit, steps, sent = self._meet(keys, places, got, self._readings, self._samples,
                                      "sample")
        self._paired(places[hit], steps, got[hit], sent)

    def _meet(self, keys: np.ndarray, extra: np.ndarray, rows: np.ndarray, mine: _Ring,
              theirs: _Ring, their_side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A batch of one side of the reading-sample join against the other side's
        waiting ones: (met, the partners' ints, their rows); the others wait in ``mine``.
        One whose partner came and left the window makes the fold inexact."""
        hit, their_extra, their_rows = theirs.find(keys, remove=True)
        wait = ~hit
        if self._seen[their_side].has(keys[wait]).any():  # its partner came and left
            self.exact = False
        if wait.any() and not mine.put(keys[wait], extra[wait], rows[wait]):
            self.exact = False
        return hit, their_extra, their_rows

    def _paired(self, places: np.ndarray, steps: np.ndarray, got: np.ndarray,
                sent: np.ndarray) -> None:
        # the reading against the wrench the sensor sent: np.allclose(atol=1e-12) each
        self.mismatch += int(np.sum(~np.isclose(got, sent, atol=1e-12).all(axis=1)))
        self._with_truths(places, steps, got)

    def _with_truths(self, places: np.ndarray, steps: np.ndarray, got: np.ndarray) -> None:
        hit, _, true = self._truths.find(steps)
        if hit.any():
            at = places[hit]
            if at[0] < (self._err_at[-1] if self._err_at else -1) or np.any(at[1:] < at[:-1]):
                self._err_ordered = False
            self._err_at.frombytes(at.astype(np.int64).tobytes())
            self._err.frombytes((got[hit] - true).tobytes())
        wait = ~hit
        if wait.any():
            if self._seen["truth"].has(steps[wait]).any():  # its truth came and left
                self.exact = False
            self._pairs.append((places[wait], steps[wait], got[wait]))

    # -- the figures ----------------------------------------------------------------
    def errors(self) -> np.ndarray:
        """Decoded minus true wrench of each reading that has both, in the readings'
        order."""
        err = np.frombuffer(self._err, dtype=np.float64).reshape(-1, 6)
        if self._err_ordered:
            return err
        return err[np.argsort(np.frombuffer(self._err_at, dtype=np.int64), kind="stable")]

    def result(self, stats: Mapping[str, schema.Stats], bitrate: float,
               sample_rate_hz: float, lockstep: bool) -> CanCheck:
        """The check's figures (only meaningful while :attr:`exact`)."""
        if not self.topic:
            return CanCheck()
        return check(self.topic, self.counts, self.asm, self.readings, self.mismatch,
                     self.errors(), stats, bitrate, sample_rate_hz, lockstep)


