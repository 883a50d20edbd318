"""Records every Zenoh message and every CAN frame of a run into one MCAP file.

Zenoh payloads are already JSON with a JSON Schema (``bus.schema``), so they are
stored verbatim, never decoded and encoded again; each record's ``log_time`` is its
sender's ``send_ns`` (read from the payload with its ``seq`` in one partial decode), so
the log's time line is when things happened, not when the recorder got to them. CAN
frames are stored as ``forcerig.CanFrame`` JSON, stamped when the recorder read them off
the bus. The writer is called straight from the recording threads, under a lock: a queue
and a writer thread of its own cost a thread wake-up per message.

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
from pathlib import Path
from typing import Any, Final

import can
import msgspec
from mcap.writer import CompressionType, Writer

from forcerig.bus import schema
from forcerig.bus.schema import CanFrame, stamp_of

FLUSH_PERIOD: Final = 0.25  # s: the most a SIGKILL of the recorder's process can lose


class _Node(msgspec.Struct):
    node: str = ""


_NODE = msgspec.json.Decoder(_Node)  # who sent a Stats, without decoding the rest


class _Channel:
    """One MCAP channel and what the recorder has seen on it."""

    __slots__ = ("id", "last_seq", "missing", "n")

    def __init__(self, channel_id: int) -> None:
        self.id = channel_id
        self.n = 0  # records written: the next record's MCAP sequence
        self.last_seq = -1  # the sender's last seq seen (-1: none yet, or no seq)
        self.missing = 0  # sender seqs skipped over: messages that never reached us


class Recorder:
    """An MCAP writer fed from any thread."""

    def __init__(self, path: Path, prefix: str = schema.PREFIX, chunk_size: int = 256 * 1024,
                 flush_period: float = FLUSH_PERIOD):
        self.path = path
        self.prefix = prefix
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("wb")
        self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="forcerig")
        self._file.flush()  # a run killed before its first chunk leaves an MCAP, not nothing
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
        self._stats_key = schema.key("stats", prefix)
        self._stats_from: set[str] = set()  # nodes whose final Stats are recorded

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
            with self._lock:
                for topic, data in records:
                    self._add(tp + topic, data)
            return
        with self._lock:
            self._add(key_expr, payload)

    def on_can(self, msg: can.Message, recv_ns: int, channel: str) -> None:
        """Write one CAN frame (topic ``can/<channel>``), stamped when it was read."""
        frame = CanFrame(
            recv_ns=recv_ns,
            arbitration_id=int(msg.arbitration_id),
            is_extended_id=bool(msg.is_extended_id),
            dlc=int(msg.dlc),
            data=list(bytes(msg.data)),
            channel=channel,
        )
        topic = f"can/{channel.replace(':', '_')}"
        with self._lock:
            ch = self._channel(topic, CanFrame)
            if ch is not None:
                self._put(ch, frame.to_json(), recv_ns)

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

    def _add(self, topic: str, payload: bytes) -> None:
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
        send_ns, seq = stamp_of(payload)
        if seq >= 0:
            if ch.last_seq >= 0 and seq > ch.last_seq + 1:
                ch.missing += seq - ch.last_seq - 1
            if seq > ch.last_seq:
                ch.last_seq = seq
        self._put(ch, payload, send_ns or time.monotonic_ns())

    def _channel(self, topic: str, kind: type[schema.Message]) -> _Channel | None:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        if self._closed:
            self.problems["after_close"] = self.problems.get("after_close", 0) + 1
            return None
        sid = self._schemas.get(kind.TYPE)
        if sid is None:
            sid = self._w.register_schema(
                kind.TYPE, "jsonschema", json.dumps(kind.json_schema()).encode())
            self._schemas[kind.TYPE] = sid
        ch = _Channel(self._w.register_channel(topic, "json", sid))
        self._channels[topic] = ch
        return ch

    def _put(self, ch: _Channel, payload: bytes, t_ns: int) -> None:
        if self._closed:
            self.problems["after_close"] = self.problems.get("after_close", 0) + 1
            return
        t = t_ns + self._wall_minus_mono
        self._w.add_message(channel_id=ch.id, log_time=t, publish_time=t, data=payload,
                            sequence=ch.n)
        ch.n += 1

    def close(self) -> None:
        """Say what was lost (``recorder`` metadata), finish the file (summary, index)."""
        missing = self.missing
        problems = dict(self.problems)
        with self._lock:
            if self._closed:
                return
            self._w.add_metadata("recorder", {
                "missing": json.dumps(missing), "problems": json.dumps(problems),
                "flush_period_s": json.dumps(self._flush_period)})
            self._closed = True
            self._w.finish()
            self._file.close()
