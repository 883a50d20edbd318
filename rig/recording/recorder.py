"""Records every Zenoh message and every CAN frame of a run into one MCAP file.

Zenoh payloads are already JSON with a JSON Schema (``bus.wire.schema``), so they are
stored verbatim, never decoded and encoded again. Each record's ``log_time`` is when it
happened, so Foxglove's time axis is the run's: in realtime the sender's clock (its
``send_ns``, read with its ``seq`` and ``step`` in one partial decode), in lockstep the
simulation's time base (``started + step * dt``: a lockstep run is as slow or fast as
its slowest node, and its wall clock says nothing of the simulated arm). ``publish_time``
is when the recorder got it, so the log also says how far behind the recorder was. CAN
frames are stored as ``forcerig.CanFrame`` JSON with the sender's timestamp the bus
carries (``send_ns``) beside the recorder's (``recv_ns``); in lockstep a frame is put at
the step of the plant state sent last before it, so it waits for the next state. The
writer is called straight from the recording threads, under a lock: a queue and a writer
thread of its own cost a thread wake-up per message.

Beside the rig's channels it writes Foxglove's (``rig.viz``: the arm's transforms, the
scene, the events as log lines, the wrench to plot), the URDF and the DBC as attachments
(``attach``), and hands every record to a live sink if there is one (``rig.liveview``).

What can be lost is counted, never silent:

- the recorder follows each sender's ``seq`` per topic; a jump is a message that never
  reached it (a full input queue drops the oldest: the orchestrator's queues are bounded),
  counted in ``missing`` and written to the file's ``recorder`` metadata at the end;
- each channel's MCAP ``sequence`` is the recorder's own count, so a reader can tell a
  record lost after the recorder (a cut file) from one lost before it.

``tick()`` (called by the recording threads at every drain) ends the open chunk once it
is FLUSH_PERIOD old, so a file cut short by a crash holds everything up to ~0.25 s
before it. The rig's configuration, seed and transports go into the file's metadata.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Final, Literal

import can
import msgspec
from mcap.writer import CompressionType

from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import CanFrame, stamp_of
from forcerig.errors import RigError
from forcerig.rig.recording.fastmcap import FastWriter
from forcerig.rig.recording.viz import Channel as VizChannel
from forcerig.rig.recording.viz import Viz

FLUSH_PERIOD: Final = 0.25  # s: the most a SIGKILL of the recorder's process can lose
#: Lockstep CAN frames held for the next plant state before they are put at the newest
#: step known (a plant that stopped sending states must not grow this without bound).
MAX_PENDING_CAN: Final = 4096

#: ``live(topic, channel, data, log_time)``: a record for a live viewer (``rig.liveview``).
LiveSink = Callable[[str, "VizChannel", bytes, int], None]


class _Node(msgspec.Struct):
    node: str = ""


_NODE = msgspec.json.Decoder(_Node)  # who sent a Stats, without decoding the rest


class _Channel:
    """One MCAP channel and what the recorder has seen on it."""

    __slots__ = ("desc", "id", "last_seq", "missing", "n", "viz")

    def __init__(self, channel_id: int, desc: VizChannel) -> None:
        self.id = channel_id
        self.desc = desc  # its topic and schema, for a live sink
        self.n = 0  # records written: the next record's MCAP sequence
        self.last_seq = -1  # the sender's last seq seen (-1: none yet, or no seq)
        self.missing = 0  # sender seqs skipped over: messages that never reached us
        self.viz = ""  # the topic under the prefix, when Foxglove's view draws from it


#: Bytes of messages per MCAP chunk. Each chunk is compressed (zstd) in one call on the
#: recording thread: ~1 ms for 256 KB on this kind of vCPU (2 ms after a sleep), which
#: the rig's ~2 MB/s filled 8 times a second, each a burst the plant could wait behind;
#: a quarter of that is a quarter of the burst, for the same CPU.
CHUNK_SIZE = 64 * 1024


class Recorder:
    """An MCAP writer fed from any thread."""

    def __init__(self, path: Path, prefix: str = schema.PREFIX, chunk_size: int = CHUNK_SIZE,
                 flush_period: float = FLUSH_PERIOD, *,
                 clock: Literal["realtime", "lockstep"] = "realtime", dt: float = 1e-3,
                 viz: Viz | None = None, live: LiveSink | None = None):
        """``clock`` and ``dt`` set the time base of ``log_time`` (see the module doc);
        ``viz`` adds Foxglove's channels; ``live`` gets every record as it is written."""
        self.path = path
        self.prefix = prefix
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("wb")
        self._w = FastWriter(self._file, chunk_size=chunk_size,
                             compression=CompressionType.ZSTD)
        self._w.start(profile="", library="forcerig")
        self._file.flush()  # a run killed before its first chunk leaves an MCAP, not nothing
        # each type's JSON Schema and decoder made now, not by the first messages: those
        # all come at the run's start, when every node starts at once (~1-2 ms a type)
        schema.warm()
        for kind in schema.BY_TYPE.values():
            schema.json_schema_bytes(kind)
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, _Channel | None] = {}  # topic -> channel; None: unknown
        self._wall_minus_mono = time.time_ns() - time.monotonic_ns()
        self.problems: dict[str, int] = {}  # bad_log_batches, unknown_topic, after_close
        self._closed = False
        self._log_prefix = schema.key(schema.LOG + "/", prefix)
        self._topic_prefix = prefix + "/"
        self._flush_period = flush_period
        self._flushed_at = time.monotonic()
        self._state_channel: _Channel | None = None
        self._stats_key = schema.key(schema.STATS, prefix)
        self._stats_from: set[str] = set()  # nodes whose final Stats are recorded
        self._lockstep = clock == "lockstep"
        self._dt_ns = round(dt * 1e9)
        self._t0 = time.time_ns()  # lockstep: the wall time of step 0
        self._step = 0  # lockstep: the newest plant step written
        self._state_send = -1  # lockstep: send_ns of the newest plant state written
        self._pending_can: list[tuple[_Channel, bytes, int, int]] = []  # (.., send_ns, recv)
        self._viz = viz
        self._live = live
        self._viz_channels: dict[str, _Channel] = {}
        self.finished = False  # the file has its summary (close() ran to its end)

    # -- what was recorded ------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Records per topic, and the recorder's problems (bad batches, unknown topics...)."""
        with self._lock:
            out = {t: c.n for t, c in self._channels.items() if c is not None}
        return out | self.problems

    @property
    def missing(self) -> dict[str, int]:
        """Per topic, the sender's messages that never reached the recorder (seq gaps)."""
        with self._lock:
            return {t: c.missing for t, c in self._channels.items()
                    if c is not None and c.missing}

    def seen(self) -> dict[str, Any]:
        """What a closing node asks before it closes (``<prefix>/recorder/seen``): per topic
        (``plant/state``...), the messages recorded plus those known lost (seq gaps), and the
        nodes whose final Stats are in the file."""
        n = len(self._topic_prefix)
        with self._lock:
            return {"topics": {t[n:]: c.n + c.missing for t, c in self._channels.items()
                               if c is not None and t.startswith(self._topic_prefix)},
                    "stats": sorted(self._stats_from)}

    @property
    def state_count(self) -> int:
        """Plant states recorded so far (the run's progress)."""
        ch = self._state_channel
        return 0 if ch is None else ch.n

    # -- producers (any thread) -----------------------------------------------------
    def on_zenoh(self, key_expr: str, payload: bytes) -> None:
        """Write one Zenoh message, stamped with its sender's time (unknown topics counted).

        A log batch (``<prefix>/log/<node>``) is written as the messages it carries, under
        one hold of the lock.
        """
        if key_expr.startswith(self._log_prefix):
            try:
                records = schema.unpack_log(payload)
            except schema.ProtocolError:
                self._problem("bad_log_batches")
                return
            tp = self._topic_prefix
            recv = time.time_ns()
            with self._lock:
                for topic, data in records:
                    self._add(tp + topic, data, recv)
            return
        recv = time.time_ns()
        with self._lock:
            self._add(key_expr, payload, recv)

    def on_can(self, msg: can.Message, recv_ns: int, channel: str) -> None:
        """Write one CAN frame (topic ``can/<channel>``), stamped by the bus's timestamp.

        ``msg.timestamp`` is the sender's (the loopback hub carries it) or the kernel's
        (SocketCAN); ``recv_ns`` is this process's monotonic time it was read.
        """
        self.on_can_frames([(round(msg.timestamp * 1e9) if msg.timestamp else 0,
                             int(msg.arbitration_id), bool(msg.is_extended_id), int(msg.dlc),
                             bytes(msg.data))], recv_ns, channel)

    def on_can_frames(self, frames: list[tuple[int, int, bool, int, bytes]], recv_ns: int,
                      channel: str) -> None:
        """Write CAN frames taken from the bus together at ``recv_ns`` (monotonic), each
        ``(bus timestamp as wall ns (0: unknown), arbitration id, extended, dlc, data)``.

        The bulk form of :meth:`on_can`: one hold of the lock for all of them.
        """
        topic = f"can/{channel.replace(':', '_')}"
        recv = recv_ns + self._wall_minus_mono
        wmm = self._wall_minus_mono
        with self._lock:
            ch = self._channel(topic, CanFrame)
            if ch is None:
                return
            for wall_ns, aid, extended, dlc, data in frames:
                send_ns = wall_ns - wmm if wall_ns else recv_ns
                payload = CanFrame(recv_ns=recv_ns, send_ns=send_ns, arbitration_id=aid,
                                   is_extended_id=extended, dlc=dlc, data=list(data),
                                   channel=channel).to_json()
                if not self._lockstep:
                    self._put(ch, payload, send_ns + wmm, recv)
                elif send_ns < self._state_send:  # sent before the newest state: at its step
                    self._put(ch, payload, self._t0 + self._step * self._dt_ns, recv)
                else:  # its step is known once the next state is in
                    self._pending_can.append((ch, payload, send_ns, recv))
                    if len(self._pending_can) > MAX_PENDING_CAN:
                        self._flush_can(None)

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        """Put a file into the log (the URDF, the DBC), so the log alone can be read."""
        with self._lock:
            if not self._closed:
                now = time.time_ns()
                self._w.add_attachment(now, now, name, media_type, data)

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        """Write a metadata record (values are stored as strings)."""
        with self._lock:
            if not self._closed:
                self._w.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v)
                                            for k, v in data.items()})

    def tick(self) -> None:
        """End the open chunk if it is FLUSH_PERIOD old (the recording threads call this)."""
        now = time.monotonic()
        if now - self._flushed_at < self._flush_period:
            return
        with self._lock:
            if not self._closed and now - self._flushed_at >= self._flush_period:
                self._w.flush()  # the chunk so far, its index, and the file's buffer
                self._flushed_at = now

    # -- the writer (all under the lock) ------------------------------------------------
    def _problem(self, kind: str) -> None:
        with self._lock:
            self.problems[kind] = self.problems.get(kind, 0) + 1

    def _add(self, topic: str, payload: bytes, recv: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            if topic in self._channels:  # known to be unknown
                self.problems["unknown_topic"] = self.problems.get("unknown_topic", 0) + 1
                return
            try:
                kind = schema.type_for_key(topic, self.prefix)
            except schema.ProtocolError:
                self._channels[topic] = None
                self.problems["unknown_topic"] = self.problems.get("unknown_topic", 0) + 1
                return
            ch = self._channel(topic, kind)
            if ch is None:
                return
            if topic.endswith("/plant/state"):
                self._state_channel = ch
        if topic == self._stats_key:
            with contextlib.suppress(msgspec.MsgspecError):
                self._stats_from.add(_NODE.decode(payload).node)
        send_ns, seq, step = stamp_of(payload)
        if seq >= 0:
            if ch.last_seq >= 0 and seq > ch.last_seq + 1:
                ch.missing += seq - ch.last_seq - 1
            if seq > ch.last_seq:
                ch.last_seq = seq
        if not self._lockstep:
            t = (send_ns + self._wall_minus_mono) if send_ns else recv
        else:
            if ch is self._state_channel and step >= 0:
                if self._pending_can:
                    self._flush_can(send_ns)
                if step >= self._step:
                    self._step, self._state_send = step, send_ns
            t = self._t0 + (step if step >= 0 else self._step) * self._dt_ns
        self._put(ch, payload, t, recv)
        if self._viz is not None and ch.viz:
            for vc, data, t_v in self._viz.feed(ch.viz, payload, t, step):
                vch = self._viz_channels.get(vc.topic)
                if vch is None:
                    vch = self._raw_channel(vc.topic, vc)
                if vch is not None:
                    self._put(vch, data, t_v, recv)

    def _flush_can(self, before_send_ns: int | None) -> None:
        """Write the held lockstep CAN frames sent before ``before_send_ns`` (all: None),
        at the newest step written so far (the state they were sent after)."""
        t = self._t0 + self._step * self._dt_ns
        keep = []
        for ch, data, send_ns, recv in self._pending_can:
            if before_send_ns is None or send_ns < before_send_ns:
                self._put(ch, data, t, recv)
            else:
                keep.append((ch, data, send_ns, recv))
        self._pending_can = keep

    def _channel(self, topic: str, kind: type[schema.Message]) -> _Channel | None:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        desc = VizChannel(topic, kind.TYPE, "jsonschema", schema.json_schema_bytes(kind), "json")
        ch = self._raw_channel(topic, desc)
        if ch is not None:
            self._channels[topic] = ch
            if topic.startswith(self._topic_prefix):
                ch.viz = topic[len(self._topic_prefix):]
        return ch

    def _raw_channel(self, topic: str, desc: VizChannel) -> _Channel | None:
        if self._closed:
            self.problems["after_close"] = self.problems.get("after_close", 0) + 1
            return None
        sid = self._schemas.get(desc.schema_name)
        if sid is None:
            sid = self._w.register_schema(desc.schema_name, desc.schema_encoding,
                                          desc.schema_data)
            self._schemas[desc.schema_name] = sid
        ch = _Channel(self._w.register_channel(topic, desc.message_encoding, sid), desc)
        if topic.startswith(self._topic_prefix + "viz/"):
            self._viz_channels[topic] = ch
        return ch

    def _put(self, ch: _Channel, payload: bytes, log_time: int, publish_time: int) -> None:
        if self._closed:
            self.problems["after_close"] = self.problems.get("after_close", 0) + 1
            return
        self._w.add_message(channel_id=ch.id, log_time=log_time, publish_time=publish_time,
                            data=payload, sequence=ch.n)
        ch.n += 1
        if self._live is not None:
            self._live(ch.desc.topic, ch.desc, payload, log_time)

    def close(self) -> None:
        """Say what was lost (``recorder`` metadata), finish the file (summary, index)."""
        missing = self.missing
        problems = dict(self.problems)
        with self._lock:
            if self._closed:
                return
            self._flush_can(None)
            self._w.add_metadata("recorder", {
                "missing": json.dumps(missing), "problems": json.dumps(problems),
                "flush_period_s": json.dumps(self._flush_period),
                "time_base": "lockstep: started + step * dt" if self._lockstep
                else "realtime: the sender's clock"})
            self._closed = True
            self._w.finish()
            self._file.close()
            self.finished = True


def add_view(path: Path, viz: Viz | None,
             metadata: Mapping[str, Mapping[str, str]] | None = None) -> int:
    """Write Foxglove's view (``rig.viz``) into a finished log, after its run: every record
    copied as it is, in file order, with the view's records beside them, as the recorder
    writes them during a run, and ``metadata``'s records after the log's own (a realtime
    run's ``timing``, judged once it is whole); ``viz`` None: only those. A realtime run
    without a live viewer is recorded without the view and gets it here, so that drawing
    the arm costs its loops nothing (on a saturated machine ~0.07 core of the recorder,
    taken from the nodes). The copy replaces the file only once it is whole; returns the
    records added.

    Not ``analysis.recover`` with a hook: that one rebuilds a damaged file from what can be
    read of it; a finished log is copied here as it is, streamed front to back a chunk at a
    time (``analysis.Records``), however long the run was. (mcap's own
    ``iter_messages(log_time_order=False)`` queues every chunk's messages before it gives
    the first: the whole log at once, 5.7 GB for a 20-minute realtime run.) A log that does
    not read to its end is left as it is (a RigError says why)."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema

    from forcerig.rig.metrics.analysis import Records

    tmp = path.with_name(path.name + ".view-tmp")
    added = 0
    head = viz.prefix + "/" if viz is not None else ""
    try:
        with tmp.open("wb") as f_out:
            records = Records(path)
            w = FastWriter(f_out, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
            w.start(profile="", library="forcerig")
            schemas: dict[tuple[str, str, bytes], int] = {}
            channels: dict[str, tuple[int, int]] = {}  # topic -> (channel id, next sequence)

            def channel(topic: str, name: str, enc: str, data: bytes, msg_enc: str) -> int:
                got = channels.get(topic)
                if got is None:
                    sid = schemas.get((name, enc, data))
                    if sid is None:
                        sid = schemas[(name, enc, data)] = w.register_schema(name, enc, data)
                    got = channels[topic] = (w.register_channel(topic, msg_enc, sid), 0)
                return got[0]

            file_schemas: dict[int, Schema] = {}
            file_channels: dict[int, Channel] = {}
            after: list[Attachment | Metadata] = []  # written after the messages, as before
            for rec in records:
                if isinstance(rec, Schema):
                    file_schemas[rec.id] = rec
                    continue
                if isinstance(rec, Channel):
                    file_channels[rec.id] = rec
                    continue
                if isinstance(rec, Attachment | Metadata):
                    after.append(rec)
                    continue
                if not isinstance(rec, Message) or rec.channel_id not in file_channels:
                    continue
                m, ch = rec, file_channels[rec.channel_id]
                sc = file_schemas.get(ch.schema_id)
                cid = channel(ch.topic, sc.name if sc else "", sc.encoding if sc else "",
                              sc.data if sc else b"", ch.message_encoding)
                w.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
                if viz is None or not ch.topic.startswith(head) or \
                        ch.message_encoding != "json":
                    continue
                for vc, data, t in viz.feed(ch.topic[len(head):], m.data, m.log_time):
                    vid = channel(vc.topic, vc.schema_name, vc.schema_encoding,
                                  vc.schema_data, vc.message_encoding)
                    n = channels[vc.topic][1]
                    w.add_message(vid, t, data, m.publish_time, n)
                    channels[vc.topic] = (vid, n + 1)
                    added += 1
            if records.damage:  # a copy of part of it must not replace the log
                raise RigError(f"{path}: not copied with its view: {records.damage}")
            for rec in after:
                if isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                     rec.data)
                else:
                    w.add_metadata(rec.name, dict(rec.metadata))
            for name, data in (metadata or {}).items():
                w.add_metadata(name, dict(data))
            w.finish()
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return added
