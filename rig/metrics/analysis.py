"""Figures from one MCAP log: counts, losses, per-hop latency, loop delay, steady state.

Everything here is computed from what the run recorded -- the JSON messages and the
raw CAN frames (decoded again with the project's DBC) -- so an analysis can be
repeated on any log, including one cut short by a failure.
"""

from __future__ import annotations

import functools
import json
import math
import struct
import zlib
from array import array
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
import numpy as np

from forcerig.bus.wire import schema
from forcerig.errors import RigError
from forcerig.rig import scenario as scen_mod
from forcerig.rig.metrics import canfold
from forcerig.rig.metrics.canfold import TAKES, CanFold, FrameCounts, frame_columns
from forcerig.rig.metrics.figures import (
    BusLoad,
    CanCheck,
    ForceMetrics,
    HopLatency,
    LinkReport,
    LoopDelay,
    Losses,
    SteadyState,
)
from forcerig.rig.metrics.logtable import Index, Table, TableBuilder, column, release_freed
from forcerig.sensor.protocol import FrameAssembler


@dataclass
class Log:
    """The decoded content of one run's MCAP file."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    #: per topic, its messages: a Table (rig.logtable) or, for a small topic, dicts
    topics: dict[str, Sequence[Mapping[str, Any]]] = field(default_factory=dict)
    log_ns: dict[str, Sequence[int]] = field(default_factory=dict)
    pub_ns: dict[str, Sequence[int]] = field(default_factory=dict)  # when the recorder got each
    damage: str = ""  # what stopped the reading of an unfinished or damaged file ("" = none)
    read: int = 0  # messages read, of every channel (Foxglove's not decoded)
    #: the CAN check folded as the log was read (read_log with ``fields``); None: the
    #: log's CAN topic is held, and checked whole
    can: CanFold | None = None

    @property
    def prefix(self) -> str:
        """The key prefix of the run (``--prefix``; ``forcerig`` by default and in logs
        written before the prefix was recorded)."""
        return self.metadata.get("forcerig", {}).get("prefix", schema.PREFIX)

    def get(self, topic: str) -> Sequence[Mapping[str, Any]]:
        """Messages of ``<prefix>/<topic>`` (or a CAN topic), in log order."""
        return self.topics.get(f"{self.prefix}/{topic}", self.topics.get(topic, []))

    @property
    def scenario(self) -> scen_mod.Scenario:
        """The scenario the run used (from the file's metadata)."""
        meta = self.metadata.get("forcerig", {})
        if "scenario" not in meta:
            raise RigError(f"{self.path}: no scenario in the MCAP metadata")
        return scen_mod.from_json(meta["scenario"])

    def events(self, kind: str = "") -> list[schema.Event]:
        """Every node's events (``<prefix>/event/NODE``), or those of one ``kind``, as the
        schema's Events."""
        return [msgspec.convert(dict(m), schema.Event) for t, v in self.topics.items()
                if "/event/" in t for m in v if not kind or m["kind"] == kind]

    def stats(self) -> dict[str, schema.Stats]:
        """Each node's final Stats (its counters and figures), by node; the last one wins."""
        return {s.node: s for s in (msgspec.convert(dict(m), schema.Stats)
                                    for m in self.get(schema.STATS))}

    def array(self, topic: str, name: str) -> np.ndarray:
        """One field of every message of a topic as a numpy array."""
        return column(self.get(topic), name, float)


MCAP_MAGIC = b"\x89MCAP0\r\n"


class Records:
    """Every record of an MCAP file, read front to back (chunks decompressed) while it is
    iterated, so that a long log is never held whole as records; once iterated,
    ``damage`` says what stopped the reading of a file that does not end properly ("" for
    one that does: a crash, a cut copy).

    Reading front to back needs no summary, so an unfinished log gives everything up to
    its last whole chunk. A file that is not an MCAP log at all is a RigError, raised
    when it is opened. (Held as a list, the records of a 3 s run were 14 MB beside the
    22 MB of their decoded messages: read_log's peak went from 34 to 22 MB.)
    """

    def __init__(self, path: Path, batched: bool = False) -> None:
        self.path = path
        self.batched = batched  # a chunk's messages as one Messages (_chunk_records)
        self.damage = ""
        with path.open("rb") as f:  # refused before anything is read or written
            head = f.read(len(MCAP_MAGIC))
        if not head:
            raise RigError(f"{path}: an empty file, not an MCAP log")
        if head != MCAP_MAGIC:
            raise RigError(f"{path}: not an MCAP log (it starts with {head[:8]!r}, an "
                           f"MCAP file with {MCAP_MAGIC!r})")

    def __iter__(self) -> Iterator[Any]:
        from mcap.records import Chunk, Footer

        path = self.path
        size = path.stat().st_size
        last: deque[bool] = deque(maxlen=3)  # were the last records footers
        with path.open("rb") as f:
            try:
                for rec in _reader_class()(f, validate_crcs=True,
                                                   emit_chunks=True).records:
                    last.append(isinstance(rec, Footer))
                    if isinstance(rec, Chunk):
                        yield from _chunk_records(rec, self.batched)
                    else:
                        yield rec
            except Exception as exc:  # the damaged or unfinished end: keep what came before
                where = f.tell()
                self.damage = (
                    f"cut short: it ends inside a record (at byte {size})" if where >= size
                    else f"damaged at byte ~{where} of {size} "
                         f"({type(exc).__name__}: {exc or 'unreadable record'})")
                return
        if not any(last):
            self.damage = "unfinished: no footer (the recorder did not close it)"


@functools.cache
def _reader_class() -> type:
    """mcap's StreamReader, but for the message indexes it reads past: they repeat what
    the chunks hold, and their parse, an entry at a time, was a fifth of a log's reading
    (3.2 s of a 60 s lockstep log's, under the profiler). The bytes are still read, so
    the data section's CRC is checked as before. (``_read_record`` is the reader's own
    dispatch of a record by its opcode.)"""
    from mcap.opcode import Opcode
    from mcap.stream_reader import StreamReader

    class Reader(StreamReader):  # type: ignore[misc]
        def _read_record(self, opcode: int, length: int) -> Any:
            if opcode == Opcode.MESSAGE_INDEX:
                self._stream.read(length)
                return None
            return super()._read_record(opcode, length)

    return Reader


#: an MCAP Message's head: channel id, sequence, log time, publish time
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_RECORD_HEAD = struct.Struct("<BQ")  # an MCAP record: opcode, length


def _chunk_records(chunk: Any, batched: bool) -> list[Any]:
    """The records of one MCAP chunk, as mcap's own reader gives them, in a fifth of its
    time: the Messages (all but a few of a log's records) are cut out of the chunk with
    one ``struct`` call each; the rest are read by mcap's record classes. The chunk is
    decompressed and its CRC checked as mcap's ``breakup_chunk`` does (its
    ``CRCValidationError`` when the check fails); its field-by-field parse of every
    Message was two thirds of the reading of a log (2.6 s of a 60 s lockstep log's).
    ``batched``: the chunk's Messages as one :class:`Messages` after its other records,
    for a reader that takes them a channel at a time (read_log).
    """
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import CRCValidationError

    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    else:  # as mcap's reader: any other name is read as uncompressed
        data = bytes(chunk.data)
    if chunk.uncompressed_crc != 0 and (crc := zlib.crc32(data)) != chunk.uncompressed_crc:
        raise CRCValidationError(expected=chunk.uncompressed_crc, actual=crc, record=chunk)
    pos, end = 0, len(data)
    message, head, body = Opcode.MESSAGE, _RECORD_HEAD.size, _MESSAGE_HEAD.size
    record_at, message_at = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    out: list[Any] = []
    batch: dict[int, tuple[list[bytes], list[int], list[int]]] = {}
    while pos < end:
        opcode, length = record_at(data, pos)
        start, pos = pos + head, pos + head + length
        if pos > end:
            raise ValueError(f"a record of {length} bytes overruns its chunk")
        if opcode == message:
            channel, seq, log_time, publish_time = message_at(data, start)
            payload = data[start + body:pos]
            if batched:
                try:
                    got = batch[channel]
                except KeyError:
                    got = batch[channel] = ([], [], [])
                got[0].append(payload)
                got[1].append(log_time)
                got[2].append(publish_time)
            else:
                out.append(Message(channel_id=channel, log_time=log_time, data=payload,
                                   publish_time=publish_time, sequence=seq))
        elif opcode in (Opcode.CHANNEL, Opcode.SCHEMA):
            kind = Channel if opcode == Opcode.CHANNEL else Schema
            out.append(kind.read(ReadDataStream(BytesIO(data[start:pos]))))
    if batch:
        out.append(Messages(batch))
    return out


class Messages(NamedTuple):
    """The messages of one chunk by channel id: (payloads, log times, publish times)."""

    by_channel: dict[int, tuple[list[bytes], list[int], list[int]]]


def _message_counts(path: Path) -> dict[int, int]:
    """Messages per channel id, as a finished log's summary says ({} if it has none)."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # an unfinished or damaged file: read without the counts
        return {}
    stats = summary.statistics if summary is not None else None
    return dict(stats.channel_message_counts) if stats is not None else {}


#: The fields of the per-step topics that the analysis of a log reads (analyse_log: the
#: figures and the rows' checks), by topic (``can`` for the CAN topic); a topic named
#: with none is only counted. read_log(path, ANALYSED) keeps these alone: a 60 s lockstep
#: log's state, for one, without dq and tau, its command without tau and err. The CAN
#: check's fields (canfold.TAKES: the frames, the wrenches) are folded as they are read,
#: not kept.
ANALYSED: dict[str, frozenset[str]] = {
    schema.STATE: frozenset({"step", "t", "seq", "send_ns", "q", "cmd_step", "cmd_seq",
                             "cmd_recv_ns", "cmd_used_ns", "mode"}),
    schema.TRUTH: frozenset({"step", "t", "seq", "send_ns", "tip_W", "f_contact_W",
                             "p_dist_W", "in_contact"}),
    schema.COMMAND: frozenset({"step", "seq", "send_ns", "state_seq", "state_recv_ns",
                               "ft_sample", "ft_recv_ns", "state_used_ns", "status"}),
    schema.SAMPLE: frozenset({"step", "seq", "send_ns", "sample", "truth_seq",
                              "truth_recv_ns", "truth_used_ns"}),
    "can": frozenset(),
    schema.WRENCH_VIZ: frozenset(),
    schema.LOOP_VIZ: frozenset(),
}

#: What the CAN check reads when it is done whole (can_check_whole): its own fields, the
#: other per-step topics only counted.
CHECKED: dict[str, frozenset[str]] = {
    **{k: frozenset() for k in ANALYSED}, **{str(k): v for k, v in TAKES.items()}}


def _kept(topic: str, fields: Mapping[str, frozenset[str]] | None) -> frozenset[str] | None:
    """The fields of ``topic`` (``<prefix>/<name>``, the prefix not known yet: the
    metadata comes last) to keep; None: all."""
    if fields is None:
        return None
    if topic.startswith("can/"):
        return fields.get("can")
    return next((v for k, v in fields.items() if topic.endswith("/" + k)), None)


def read_log(path: Path, fields: Mapping[str, frozenset[str]] | None = None,
             fold_can: bool | None = None) -> Log:
    """Read every message and metadata record of an MCAP file.

    ``fields``: by topic, the fields to keep (:data:`ANALYSED`: those the analysis reads);
    the topics it does not name are read whole, and so is every topic without it. With
    it, the recorder's stamps (``log_ns``, ``pub_ns``) are not kept: the figures use the
    messages' own. ``fold_can`` (by default: when ``fields`` is given): the CAN check is
    folded as the log is read (``log.can``, a :class:`canfold.CanFold`), so that the
    frames and the wrenches it reads need not be kept. A log that is unfinished or
    damaged at its end is read up to there: ``log.damage`` says what stopped the reading
    (and ``forcerig recover`` writes a finished copy).
    """
    from mcap.records import Channel, Message, Metadata, Schema

    if not path.is_file():
        raise RigError(f"no such log: {path}")
    log = Log(path)
    counts = _message_counts(path)
    records = Records(path, batched=True)
    channels: dict[int, str] = {}
    schemas: dict[int, str] = {}
    tables: dict[str, TableBuilder] = {}
    stamps: dict[str, tuple[array[int], array[int]]] = {}  # 8 bytes a stamp, not 36
    other = 0  # messages of channels that are not JSON (Foxglove's protobuf view)
    stamped = fields is None  # the recorder's stamps: the figures read none (16 B a message)
    if fold_can is None:
        fold_can = fields is not None
    fold = CanFold() if fold_can else None
    for rec in records:
        if isinstance(rec, Messages):
            for channel, (payloads, log_times, pub_times) in rec.by_channel.items():
                topic = channels.get(channel)
                if topic is None:
                    other += len(payloads)
                    continue
                tables[topic].extend(payloads)
                if stamped:
                    log_ns, pub_ns = stamps[topic]
                    log_ns.extend(log_times)
                    pub_ns.extend(pub_times)
        elif isinstance(rec, Message):  # one outside a chunk
            topic = channels.get(rec.channel_id)
            if topic is None:
                other += 1
                continue
            tables[topic].extend([rec.data])
            if stamped:
                log_ns, pub_ns = stamps[topic]
                log_ns.append(rec.log_time)
                pub_ns.append(rec.publish_time)
        elif isinstance(rec, Channel):
            if rec.message_encoding == "json":
                channels[rec.id] = rec.topic
                # the channel's schema names its type: a batch is decoded into it
                kind = schema.BY_TYPE.get(schemas.get(rec.schema_id, ""))
                keep = _kept(rec.topic, fields)
                tap = _fold_tap(fold, rec.topic) if fold is not None else None
                tables.setdefault(rec.topic, TableBuilder(kind, counts.get(rec.id, 0), keep,
                                                          tap))
                stamps.setdefault(rec.topic, (array("Q"), array("Q")))
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Metadata):
            log.metadata[rec.name] = dict(rec.metadata)
    for topic, builder in tables.items():
        msgs = builder.build()
        if not msgs:
            continue
        log.topics[topic] = msgs
        if not stamped:
            continue
        log_ns, pub_ns = stamps[topic]
        if len(log_ns) != len(msgs):  # an unreadable message was left out: so are its stamps
            keep = builder.kept
            log_ns = array("Q", (log_ns[i] for i in keep))
            pub_ns = array("Q", (pub_ns[i] for i in keep))
        log.log_ns[topic], log.pub_ns[topic] = log_ns, pub_ns
    log.damage = records.damage
    log.read = sum(len(v) for v in log.topics.values()) + other
    release_freed()  # the batches' heap, left in pieces (~0.1 GB of a 20-minute run's)
    if fold is not None:
        # the check is of the log's first CAN topic (can_check_whole): the one folded?
        first = next((t for t in log.topics if t.startswith("can/")), "")
        if first != fold.topic:
            fold.exact = False
        log.can = fold
    return log


def _fold_tap(fold: CanFold, topic: str) -> Any:
    """The tap (TableBuilder's) by which ``topic``'s batches reach the CAN fold, if they
    do: the first CAN topic's frames, the samples, the truths."""
    if topic.startswith("can/"):
        if fold.topic:
            return None
        fold.topic = topic
        return TAKES["can"], fold.frames
    for name, take in ((schema.SAMPLE, fold.samples), (schema.TRUTH, fold.truths)):
        if topic.endswith("/" + name):
            return TAKES[name], take
    return None


def recover(path: Path, out: Path) -> tuple[int, str]:
    """Write a finished copy of a log, unfinished or damaged at its end, to ``out`` (like
    ``mcap recover``): every schema, channel, message, metadata and attachment that can
    be read, in order. Returns (messages written, what was wrong with the original)."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    records = Records(path)
    n = 0
    with out.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="forcerig recover")
        schemas: dict[int, int] = {0: 0}
        channels: dict[int, int] = {}
        for rec in records:
            if isinstance(rec, Schema):
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.schema_id in schemas:
                channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                      schemas[rec.schema_id], rec.metadata)
            elif isinstance(rec, Message) and rec.channel_id in channels:
                w.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                              rec.publish_time, rec.sequence)
                n += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                 rec.data)
        w.finish()
    return n, records.damage


def _pct(values: np.ndarray) -> HopLatency:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return HopLatency(n=0)
    return HopLatency(n=int(a.size), p50_us=float(np.percentile(a, 50) / 1e3),
                      p99_us=float(np.percentile(a, 99) / 1e3), max_us=float(a.max() / 1e3))


def sent_count(stats: Mapping[str, schema.Stats], topic: str) -> int | None:
    """How many messages on ``topic`` its sender says it logged (its final Stats, by
    node); None where no sender said."""
    name = schema.sent_counter(topic.split("/", 1)[1] if "/" in topic else topic)
    found = [s.counters[name] for s in stats.values() if name in s.counters]
    return sum(found) if found else None


def log_losses(log: Log) -> dict[str, Losses]:
    """:func:`sequence_gaps` of every sequenced topic of a log, against its senders' counts."""
    stats = log.stats()
    return {t: sequence_gaps(v, sent_count(stats, t)) for t, v in sorted(log.topics.items())
            if not t.startswith("can/")
            and t.split("/")[1] not in (schema.EVENT, schema.STATS, schema.CONTROL, "viz")}


def sequence_gaps(msgs: Sequence[Mapping[str, Any]], sent: int | None = None) -> Losses:
    """Messages received, lost and duplicated, of one topic.

    Without ``sent`` a loss is a gap in the seqs; with it (the sender's own count, from its
    final Stats) every message it sent and the log lacks is lost, the first and the last
    ones included. ``sent`` is None in the result where the sender's count is unknown.
    """
    if isinstance(msgs, Table):
        seqs = np.sort(msgs.column("seq")) if "seq" in msgs.cols else np.zeros(0, np.int64)
    else:  # numpy: as Python ints and their set, a 20-minute run's were ~0.1 GB at once
        seqs = np.sort(np.asarray([m["seq"] for m in msgs if "seq" in m], dtype=np.int64))
    uniq = int(np.count_nonzero(seqs[1:] != seqs[:-1])) + 1 if seqs.size else 0
    if sent is not None:
        lost = max(sent - uniq, 0)
    else:
        lost = int(seqs[-1]) - int(seqs[0]) + 1 - uniq if seqs.size else 0
    return Losses(received=int(seqs.size), lost=lost, duplicates=int(seqs.size) - uniq,
                  sent=sent)


#: the hops whose latency a log gives, in the order the figures list them
HOPS = ("plant->controller (state)", "controller->plant (command)", "plant->sensor (truth)",
        "sensor->controller (CAN)", "end to end (state sent -> its command at the plant)")


#: The hops whose receiver says when its loop used what arrived (``*_used_ns``).
WAITED = HOPS[:4]


def latency(log: Log) -> dict[str, HopLatency]:
    """Per-hop latency in flight (p50/p99/max in us): sent -> arrived in the receiving
    process (a hop's samples made, summed up and let go before the next one's)."""
    got = {hop: _pct(v) for hop, v in _hop_samples(log)}
    return {hop: got.get(hop, HopLatency(n=0)) for hop in HOPS}


def waiting(log: Log) -> dict[str, HopLatency]:
    """Per hop, how long what arrived waited for the receiver's loop to use it (p50/p99/
    max in us): arrived -> used. n = 0 for a hop whose receiver did not say when it used
    its messages (a log of an older rig, or a controller from outside that leaves
    ``state_used_ns`` out)."""
    got = {hop: _pct(v) for hop, v in _wait_samples(log)}
    return {hop: got.get(hop, HopLatency(n=0)) for hop in WAITED}


def _wait_samples(log: Log) -> Iterator[tuple[str, np.ndarray]]:
    """(hop, used - arrived) of each hop whose receiver logs when it used a message."""
    st, cm, sm = log.get(schema.STATE), log.get(schema.COMMAND), log.get(schema.SAMPLE)
    i64 = np.int64

    def said(used: np.ndarray, arrived: np.ndarray) -> np.ndarray:
        ok = (used != 0) & (arrived != 0)
        return used[ok] - arrived[ok]

    def used_of(msgs: Any, name: str) -> np.ndarray:  # 0 where a log predates the field
        try:
            return column(msgs, name, i64)
        except (KeyError, ValueError, TypeError):
            return np.zeros(len(msgs), i64)

    if cm:
        used = used_of(cm, "state_used_ns")
        yield "plant->controller (state)", said(used, column(cm, "state_recv_ns", i64))
        # each F/T sample at the first command that used it
        ft = column(cm, "ft_sample", i64)
        first = np.zeros(len(ft), bool)
        first[np.unique(ft, return_index=True)[1]] = True
        first &= ft >= 0
        yield "sensor->controller (CAN)", said(used[first], column(cm, "ft_recv_ns", i64)[first])
    if st:
        cmd_seq = column(st, "cmd_seq", i64)
        first = np.zeros(len(cmd_seq), bool)
        first[np.unique(cmd_seq, return_index=True)[1]] = True
        first &= cmd_seq >= 0
        yield "controller->plant (command)", said(used_of(st, "cmd_used_ns")[first],
                                                  column(st, "cmd_recv_ns", i64)[first])
    if sm:
        yield "plant->sensor (truth)", said(used_of(sm, "truth_used_ns"),
                                            column(sm, "truth_recv_ns", i64))


def latency_samples(log: Log) -> dict[str, np.ndarray]:
    """Every per-hop latency of the run, ns, by hop (receive stamp minus send stamp), as
    int64 arrays (as Python lists, a 20-minute run's were ~0.2 GB at once).

    Receive stamps are taken when a message is handed to the receiver's loop, so an
    injected impairment is included. Under lockstep they are real too (the transport's
    time), but the loop waits for them, so they say nothing about stability there.
    """
    got = dict(_hop_samples(log))
    return {hop: got.get(hop, np.zeros(0, np.int64)) for hop in HOPS}


def _hop_samples(log: Log) -> Iterator[tuple[str, np.ndarray]]:
    """(hop, its latencies) of each hop the log has, one at a time (see latency_samples)."""
    st, tr = log.get(schema.STATE), log.get(schema.TRUTH)
    cm, sm = log.get(schema.COMMAND), log.get(schema.SAMPLE)
    i64 = np.int64
    if cm and st:
        by_seq = Index(column(st, "seq", i64))
        st_send = column(st, "send_ns", i64)
        # each command: the state it answered, sent -> received by the controller
        recv = column(cm, "state_recv_ns", i64)
        found, at = by_seq.find(column(cm, "state_seq", i64))
        ok = found & (recv != 0)
        yield "plant->controller (state)", recv[ok] - st_send[at[ok]]
        del recv, found, at, ok
        # each command once, at the first state that says it was applied
        cmd_seq = column(st, "cmd_seq", i64)
        found, at = Index(column(cm, "seq", i64)).find(cmd_seq)
        if bool(np.all(cmd_seq[1:] >= cmd_seq[:-1])):  # as a rule: each where it changes
            first = np.ones(len(cmd_seq), bool)
            first[1:] = cmd_seq[1:] != cmd_seq[:-1]
        else:
            first = np.zeros(len(cmd_seq), bool)
            first[np.unique(cmd_seq, return_index=True)[1]] = True
        del cmd_seq
        use = np.flatnonzero(found & first)
        del found, first
        at = at[use]
        arrived = column(st, "cmd_recv_ns", i64)[use]
        del use
        yield "controller->plant (command)", arrived - column(cm, "send_ns", i64)[at]
        found, at = by_seq.find(column(cm, "state_seq", i64)[at])
        yield ("end to end (state sent -> its command at the plant)",
               arrived[found] - st_send[at[found]])
        del by_seq, st_send, arrived, found, at
    by_sample = Index(column(sm, "sample", i64)) if sm else None  # both hops below
    if cm and by_sample is not None:
        recv = column(cm, "ft_recv_ns", i64)
        found, at = by_sample.find(column(cm, "ft_sample", i64))
        ok = found & (recv != 0)
        yield "sensor->controller (CAN)", recv[ok] - column(sm, "send_ns", i64)[at[ok]]
        del recv, found, at, ok
    if by_sample is not None and tr:
        own = None if by_sample.ordered else by_sample.in_dict_order()  # last wins
        del by_sample
        pick = (lambda c: c) if own is None else (lambda c: c[own])  # None: each its own
        found, at = Index(column(tr, "seq", i64)).find(pick(column(sm, "truth_seq", i64)))
        yield "plant->sensor (truth)", (pick(column(sm, "truth_recv_ns", i64))[found]
                                        - column(tr, "send_ns", i64)[at[found]])


def loop_delays(log: Log) -> tuple[np.ndarray, np.ndarray]:
    """(t, delay): for each step that applied a command, how many steps old its state was."""
    # a state reports the command applied during the step that led to it (step - 1)
    states = log.get(schema.STATE)
    if not states:
        return np.zeros(0), np.zeros(0, dtype=int)
    cmd_step = column(states, "cmd_step", np.int64)
    applied = cmd_step >= 0
    return (column(states, "t", float)[applied],
            (column(states, "step", np.int64)[applied] - 1 - cmd_step[applied]).astype(int))


def loop_delay(log: Log, nominal: int) -> LoopDelay:
    """How many steps old the applied command was; late = older than ``nominal``."""
    a = loop_delays(log)[1]
    if not a.size:
        return LoopDelay()
    hist = {str(i): int(np.sum(a == i)) for i in range(int(a.min()), min(int(a.max()), 8) + 1)}
    return LoopDelay(n=int(a.size), nominal=nominal, histogram=hist,
                     late=int(np.sum(a > nominal)), late_fraction=float(np.mean(a > nominal)),
                     max=int(a.max()))


LINK_COUNTERS = ("lost", "out_of_order", "duplicates", "in_flight_at_end", "deliver_errors")
REUSE_COUNTERS = {"plant": ("command_reused", "late_commands", "watchdog_trips"),
                  "controller": ("state_reused", "ft_stale", "ft_missing"),
                  "sensor": ("truth_reused",)}


def links(log: Log) -> LinkReport:
    """What the network did to each link and how the receivers coped, from their counters.

    Per link: messages lost, arriving out of order (older than one already used: dropped),
    duplicated (dropped), in flight when the run ended; per node: the steps it had to
    reuse an old message (no fresh one had arrived), late commands, stale F/T readings.
    The impairment settings and seed come from the log's metadata.
    """
    stats = {node: m.counters for node, m in log.stats().items()}
    out = LinkReport()
    for link, text in log.metadata.get("impairments", {}).items():
        if link == "seed":
            out.seed = int(text)
            continue
        imp = json.loads(text)
        defaults = {"delay": 0.0, "jitter": 0.0, "loss": 0.0, "ge_p": 0.0, "reorder": 0.0,
                    "duplicate": 0.0}
        changed = {k: v for k, v in imp.items() if k in defaults and v != defaults[k]}
        out.impairments[link] = changed
    link_names = ("state", "truth", "can", "command", "ft")
    for node, counters in stats.items():
        for link in link_names:
            for kind in LINK_COUNTERS:
                v = counters.get(f"{link}_{kind}", 0)
                if v:
                    out.links.setdefault(link, {})[kind] = v
        for name in REUSE_COUNTERS.get(node, ()):
            if counters.get(name):
                out.receivers.setdefault(node, {})[name] = counters[name]
    return out


def bus_load(frames: Sequence[Mapping[str, Any]], bitrate: float,
             sample_rate_hz: float | None = None, lockstep: bool = False) -> BusLoad | None:
    """The share of the bus's time the recorded frames took, at ``bitrate`` bit/s.

    An estimate from the log (the frames are not spaced on the rig's buses): between no
    stuffing and the worst case, over the bus time the frames span, the first of these
    the log has (``time_base`` in the result says which):

    - ``sample_rate``, in lockstep: the sensor's n samples (its FT_DATA_B frames) at its
      configured ``sample_rate_hz`` take n / rate s of the simulation's time, the bus's
      time there; the senders' clocks say only how fast the simulation ran;
    - ``send_ns``: the frames' own timestamps (the sender's on the loopback hub, the
      kernel's on SocketCAN), when every frame carries one (nonzero);
    - ``sample_rate``, for a log whose frames carry none;
    - ``recv_ns``: when the recorder read them. A recorder that lagged and caught up
      squeezes this span and the load reads high (29-35% in a demo log where the
      sensor's rate gives 22-27%).
    """
    counts = FrameCounts()
    counts.add(frame_columns(frames), len(frames))
    return counts.load(bitrate, sample_rate_hz, lockstep=lockstep)


CHECK_SLICE = 1 << 16  # frames (readings) can_check takes as Python values (compares) at once


def can_check(log: Log) -> CanCheck:
    """Decode the recorded CAN frames with the DBC and hold them against the sensor's log:
    as the log was read (``log.can``), or whole (:func:`can_check_whole`) for a log held
    whole, or whose joins the fold found ambiguous (the log is then read again for it)."""
    fold = log.can
    if fold is None:
        return can_check_whole(log)
    if not fold.exact:
        return can_check_whole(read_log(log.path, CHECKED, fold_can=False))
    scen = log.scenario
    return fold.result(log.stats(), scen.link.can_bitrate, scen.sensor.rate_hz,
                       lockstep=scen.run.clock == "lockstep")


def can_check_whole(log: Log) -> CanCheck:
    """:func:`can_check` of a log whose CAN topic and wrenches are held: the reference
    the fold (rig.metrics.canfold) is the same as."""
    topic = next((t for t in log.topics if t.startswith("can/")), None)
    if topic is None:
        return CanCheck()
    frames = log.topics[topic]
    asm, counts = FrameAssembler(), FrameCounts()
    cols = frame_columns(frames)
    samples, wrenches = [], []
    for lo in range(0, len(frames), CHECK_SLICE):  # the frames' fields a slice at a time
        part = {k: v[lo:lo + CHECK_SLICE] for k, v in cols.items()}
        n = min(CHECK_SLICE, len(frames) - lo)
        counts.add(part, n)
        keys, got = canfold.decode(asm, part, n)
        samples.append(keys)
        wrenches.append(got)
    keys = np.concatenate(samples) if samples else np.zeros(0, np.int64)
    sm, tr = log.get(schema.SAMPLE), log.get(schema.TRUTH)
    mismatch = 0
    err = np.zeros((0, 6))
    if keys.size and sm:
        found, at = Index(column(sm, "sample", np.int64)).find(keys)
        got = np.concatenate(wrenches)[found]
        del wrenches
        sent_w = column(sm, "wrench_S", float)[at[found]]
        # np.allclose(reading, sent, atol=1e-12) of each sample, a slice at a time (its
        # temporaries, whole, were ~0.2 GB of a 20-minute run's check)
        mismatch = sum(int(np.sum(~np.isclose(got[i:i + CHECK_SLICE],
                                              sent_w[i:i + CHECK_SLICE], atol=1e-12).all(axis=1)))
                       for i in range(0, len(got), CHECK_SLICE))
        del sent_w
        if tr:
            f2, at2 = Index(column(tr, "step", np.int64)).find(
                column(sm, "step", np.int64)[at[found]])
            err = got[f2] - column(tr, "wrench_S", float)[at2[f2]]
    scen = log.scenario
    return canfold.check(topic, counts, asm, int(keys.size), mismatch, err, log.stats(),
                         scen.link.can_bitrate, scen.sensor.rate_hz,
                         lockstep=scen.run.clock == "lockstep")


def steady_state(log: Log, settle: float) -> SteadyState | None:
    """Means and spreads over the last ``settle`` fraction of the run (None: too short)."""
    states = log.get(schema.STATE)
    truths = log.get(schema.TRUTH)
    if len(states) < 10:
        return None
    n0 = int(len(states) * (1 - settle))
    q = column(states[n0:], "q")
    tip = column(truths[n0:], "tip_W")
    pd = column(truths[n0:], "p_dist_W")
    # the bound (3.11) measured: over the truths' own window, which is the states' unless
    # the log lacks some
    nt = int(len(truths) * (1 - settle))
    return SteadyState(
        window_s=[states[n0]["t"], states[-1]["t"]], q=q.mean(axis=0).tolist(),
        q_spread=float(np.max(q.max(axis=0) - q.min(axis=0))), tip=tip.mean(axis=0).tolist(),
        tip_spread=_spread(tip), p_dist=pd.mean(axis=0).tolist(),
        p_dist_bound=_spread(pd if nt == n0 else column(truths[nt:], "p_dist_W")))


def _spread(x: np.ndarray) -> float:
    """The largest distance of a point of ``x`` (one a row) from their mean."""
    return float(np.max(np.linalg.norm(x - x.mean(axis=0), axis=1)))


def _envelope_rate(err: np.ndarray, dt: float, window_s: float = 0.1,
                   skip_s: float = 0.3) -> float:
    """Log-slope (1/s) of the peak |error| in successive windows after ``skip_s``.

    Near a stability boundary the slowest mode grows or decays at a fraction of a
    unit per second: the whole record after the contact transient is used.
    """
    w = max(int(window_s / dt), 2)
    half = err[int(skip_s / dt):]
    peaks = np.asarray([half[i:i + w].max() for i in range(0, half.size - w + 1, w)])
    if peaks.size < 3:
        return math.nan
    t = np.arange(peaks.size) * w * dt
    return float(np.polyfit(t, np.log(np.maximum(peaks, 1e-9)), 1)[0])


def merge_solver_gaps(f: np.ndarray, contact: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Undo DART's one-step contact gaps: (force, contact, number of gaps merged).

    On a resting rigid contact DART's solver now and then reports no contact for one
    step and twice the force the next (measured on the demo: 0 N then 20.8 N around
    10.4 N, the tip still to under 1 um): the contact impulse lands in the next step.
    Such a pair -- in contact, out for exactly one step, in again -- is replaced by its
    mean over the two steps (the impulse is kept) and counted, so that it is not taken
    for a bounce. A real lift-off lasts longer than one step and is left alone.
    """
    f, contact = f.copy(), contact.copy()
    gaps = 0
    for k in np.flatnonzero(contact[:-2] & ~contact[1:-1] & contact[2:]) + 1:
        mean = 0.5 * (f[k] + f[k + 1])
        f[k] = f[k + 1] = mean
        contact[k] = True
        gaps += 1
    return f, contact, gaps


HELD_MAX = 0.05  # share of the settle window the arm may be held and a run still be judged
#: After the first contact, how long the impact's transient is left out of the growth test.
CONTACT_TRANSIENT_S = 0.3
#: The force classes that show an unstable loop: a growth, contact that keeps breaking, or
#: contact made, then broken for good (the loop threw the tool off the surface).
UNSTABLE_CLASSES = frozenset({"diverging", "bouncing", "contact lost"})


def force_metrics(log: Log, scen: scen_mod.Scenario, f_des: float | None = None
                  ) -> ForceMetrics:
    """Contact-force figures: final error, oscillation, divergence, contact losses.

    The force is the one the arm exerts on the surface along -normal (truth from the
    plant), with DART's one-step contact gaps merged (:func:`merge_solver_gaps`).
    Classification, in order: ``diverging`` (the plant stopped at a limit, or the force
    error's envelope grows after the contact transient: its second half more than twice
    its first, :data:`CONTACT_TRANSIENT_S` after the first contact), ``held`` (over more
    than :data:`HELD_MAX` of the settle window the plant held the arm instead of applying
    a command: refused, stale or missing commands), ``bouncing`` (contact broke and was
    made again at least three times after the first contact, and still breaks in the
    settle window: persistently, not only at the impact), ``contact lost`` (contact was made,
    then broken, and never made again over the settle window: the force is 0 there, which is
    no convergence to f_des), ``oscillating`` (the force
    still swings by more than 10% of f_des over the settle window, 5-95 percentile
    range), else ``converged``. Only ``diverging``, ``bouncing`` and ``contact lost`` are
    evidence of an unstable loop (:data:`UNSTABLE_CLASSES`); ``converged`` of a stable one.
    """
    truths = log.get(schema.TRUTH)
    if not truths:
        return ForceMetrics(cls="no data")
    n = -np.asarray(scen.environment.normal, dtype=float)
    n /= np.linalg.norm(n)
    t = column(truths, "t")
    f = -column(truths, "f_contact_W") @ n
    contact = column(truths, "in_contact", bool)
    f, contact, gaps = merge_solver_gaps(f, contact)
    first = int(np.argmax(contact)) if contact.any() else len(contact)
    after = contact[first:]
    lost_at = np.flatnonzero(after[:-1] & ~after[1:]) + first  # empty for < 2 samples
    losses = int(lost_at.size)
    limit = log.events("limit_stop")
    n0 = int(len(f) * (1 - scen.run.settle))
    losses_window = int(np.count_nonzero(lost_at >= n0))
    win = f[n0:]
    target = scen.controller.f_des if f_des is None else f_des
    # sustained swing: the 5-95 percentile range, so that one short transient (the
    # loop's answer to a timing hiccup, ~10 ms of a 0.9 s window) is not an oscillation
    swing = float(np.percentile(win, 95) - np.percentile(win, 5)) if win.size else math.inf
    # the force envelope in the first and second halves after the contact transient (the
    # impact's own peak is not a growth)
    tail = np.abs(f[first:] - target)
    grown = tail[int(CONTACT_TRANSIENT_S / scen.run.dt):]
    half = grown.size // 2
    grows = half > 10 and float(grown[half:].max()) > 2.0 * float(grown[:half].max()) + 1.0
    out = ForceMetrics(
        cls="", f_des=target, first_contact_s=float(t[first]) if first < len(t) else None,
        contact_losses=losses, contact_losses_window=losses_window,
        solver_gaps_merged=gaps, max_force=float(f.max()),
        mean_force_window=float(win.mean()) if win.size else None,
        error_window=float(abs(win.mean() - target)) if win.size else None,
        swing_window=swing,
        peak_to_peak_window=float(win.max() - win.min()) if win.size else math.inf,
        stopped_by_limit=bool(limit), duration_s=float(t[-1]))
    # the arm held (commands refused, stale or missing) over the window: whatever the force
    # did, it is not the law's doing -- "converged" needs the commands to have been applied
    states = log.get(schema.STATE)
    modes = [m["mode"] for m in states[int(len(states) * (1 - scen.run.settle)):]]
    held = sum(1 for m in modes if m != "run") / len(modes) if modes else None
    out.held_window = held  # None: a log without the plant's states
    if limit or grows:
        cls = "diverging"
    elif held is not None and held > HELD_MAX:
        cls = "held"
    elif losses >= 3 and losses_window:
        cls = "bouncing"
    elif losses and contact[n0:].size and not contact[n0:].any():
        cls = "contact lost"
    elif swing > 0.1 * max(abs(target), 1.0):
        cls = "oscillating"
    else:
        cls = "converged"
    out.cls = cls
    # the trend of the force error's envelope after contact, 1/s (< 0: dying out):
    # near a stability boundary an oscillation decays too slowly to have settled
    out.envelope_rate_per_s = _envelope_rate(tail, scen.run.dt, skip_s=CONTACT_TRANSIENT_S)
    if win.size > 16 and cls in ("oscillating", "bouncing"):
        spec = np.abs(np.fft.rfft(win - win.mean()))
        freqs = np.fft.rfftfreq(win.size, scen.run.dt)
        out.oscillation_hz = float(freqs[1:][np.argmax(spec[1:])])
    err = np.abs(f - target)
    settled = np.flatnonzero(err > 0.05 * max(abs(target), 1.0))
    out.settling_time_s = (float(t[settled[-1] + 1]) if settled.size and
                              settled[-1] + 1 < len(t) else (float(t[first]) if not
                                                             settled.size else None))
    return out
