"""Records every Zenoh message and every CAN frame of a run into one MCAP file.

Zenoh payloads are already JSON with a JSON Schema (``bus.schema``), so they are
stored verbatim, never decoded and encoded again; each record's ``log_time`` is its
sender's ``send_ns`` (read from the payload without decoding the rest), so the log's
time line is when things happened, not when the recorder got to them. CAN frames are
stored as ``forcerig.CanFrame`` JSON, stamped when the recorder read them off the bus.
The writer is called straight from the recording threads, under a lock: a queue and a
writer thread of its own cost a thread wake-up per message. Chunks are small so that a
file cut short by a crash still holds everything up to its last chunk. The rig's
configuration, seed and transports go into the file's metadata.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import can
from mcap.writer import CompressionType, Writer

from forcerig.bus import schema
from forcerig.bus.schema import CanFrame, send_ns_of


class Recorder:
    """An MCAP writer fed from any thread."""

    def __init__(self, path: Path, prefix: str = schema.PREFIX, chunk_size: int = 256 * 1024):
        self.path = path
        self.prefix = prefix
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("wb")
        self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="forcerig")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, int]] = {}  # topic -> (channel id, next sequence)
        self._wall_minus_mono = time.time_ns() - time.monotonic_ns()
        self.counts: dict[str, int] = {}
        self.state_count = 0
        self._closed = False
        self._log_prefix = schema.key(schema.LOG + "/", prefix)

    # -- producers (any thread) -----------------------------------------------------
    def on_zenoh(self, key_expr: str, payload: bytes) -> None:
        """Write one Zenoh message, stamped with its sender's time (unknown topics counted).

        A log batch (``<prefix>/log/<node>``) is written as the messages it carries.
        """
        if key_expr.startswith(self._log_prefix):
            try:
                records = schema.unpack_log(payload)
            except schema.ProtocolError:
                self.counts["bad_log_batches"] = self.counts.get("bad_log_batches", 0) + 1
                return
            for topic, data in records:
                self.on_zenoh(schema.key(topic, self.prefix), data)
            return
        if key_expr.endswith("/plant/state"):
            self.state_count += 1
        try:
            kind = schema.type_for_key(key_expr, self.prefix)
        except Exception:
            self.counts["unknown_topic"] = self.counts.get("unknown_topic", 0) + 1
            return
        send_ns = send_ns_of(payload) or time.monotonic_ns()
        self._write(key_expr, kind, payload, send_ns, send_ns)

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
        self._write(f"can/{channel.replace(':', '_')}", CanFrame, frame.to_json(), recv_ns,
                    recv_ns)

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        """Write a metadata record (values are stored as strings)."""
        with self._lock:
            if not self._closed:
                self._w.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v)
                                            for k, v in data.items()})

    # -- the writer -----------------------------------------------------------------
    def _write(self, topic: str, kind: type[schema.Message], payload: bytes, log_ns: int,
               publish_ns: int) -> None:
        with self._lock:
            if self._closed:
                self.counts["after_close"] = self.counts.get("after_close", 0) + 1
                return
            ch = self._channels.get(topic)
            if ch is None:
                sid = self._schemas.get(kind.TYPE)
                if sid is None:
                    sid = self._w.register_schema(
                        kind.TYPE, "jsonschema", json.dumps(kind.json_schema()).encode())
                    self._schemas[kind.TYPE] = sid
                ch = (self._w.register_channel(topic, "json", sid), 0)
            self._channels[topic] = (ch[0], ch[1] + 1)
            self.counts[topic] = self.counts.get(topic, 0) + 1
            self._w.add_message(channel_id=ch[0], log_time=log_ns + self._wall_minus_mono,
                                publish_time=publish_ns + self._wall_minus_mono, data=payload,
                                sequence=ch[1])

    def close(self) -> None:
        """Finish the file (summary, index) and close it."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._w.finish()
            self._file.close()
