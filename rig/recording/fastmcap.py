"""mcap's Writer with its per-message path made cheap: the same file, byte for byte.

The recorder writes every message of a realtime run as it happens (~6,000 a second at
1 kHz) on a 2-core machine whose loops need the CPU. mcap's ``Writer.add_message`` builds
a ``Message`` record object and writes it field by field through ``RecordBuilder`` (five
``struct.pack`` calls and a seek back for the length), and its ``MessageIndex`` writes two
``struct.pack`` calls per message when a chunk is closed: ~12 us a message here, most of
the recorder's CPU. :class:`FastWriter` writes a message's record with one ``pack`` into
the open chunk's buffer and keeps the chunk's and the file's bookkeeping as the base class
does, and the chunk's message indexes pack their records in one call each. Everything else
(schemas, channels, chunk compression and indexes, metadata, attachments, the summary) is
mcap's own. ``tests/test_recorder.py`` holds the file it writes to mcap's, byte for byte.

It reads three of the base class's private attributes (the statistics, the chunk builder
and its buffer); where an mcap release lacks them, :class:`FastWriter` is mcap's Writer
unchanged (``FastWriter.fast`` says which).
"""

from __future__ import annotations

import struct
from typing import Any, Final

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

__all__ = ["FastWriter"]

#: opcode, record length, channel id, sequence, log time, publish time (MCAP's Message)
_MESSAGE: Final = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS: Final = _MESSAGE.size - 9  # the record's length less its data
_INDEX_HEAD: Final = struct.Struct("<BQHI")  # opcode, record length, channel id, bytes


class _PackedIndex(MessageIndex):
    """A chunk's message index for one channel, written with one ``pack`` of its records."""

    def write(self, stream: Any) -> None:
        n = len(self.records)
        flat = [v for rec in self.records for v in rec]
        stream.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 16 * n, self.channel_id, 16 * n)
                     + struct.pack(f"<{2 * n}Q", *flat))


class FastWriter(Writer):
    """``mcap.writer.Writer`` whose ``add_message`` costs one ``pack`` (see the module doc)."""

    def __init__(self, output: Any, **kwargs: Any) -> None:
        super().__init__(output, **kwargs)
        self._chunk_limit = kwargs.get("chunk_size", 1024 * 1024)
        self._stats = getattr(self, "_Writer__statistics", None)
        self._chunk = getattr(self, "_Writer__chunk_builder", None)
        self._finalize = getattr(self, "_Writer__maybe_finalize_chunk", None)
        buf = getattr(getattr(self._chunk, "record_writer", None), "_buffer", None)
        self.fast = None not in (self._stats, self._chunk, self._finalize) and \
            hasattr(buf, "tell") and hasattr(self._chunk, "message_indices")

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """As ``Writer.add_message``: the message into the open chunk (closed when full)."""
        if not self.fast:
            super().add_message(channel_id, log_time, data, publish_time, sequence)
            return
        st, cb = self._stats, self._chunk
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _PackedIndex(channel_id, [])
        buf = cb.record_writer._buffer
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id,
                                sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_limit:
            self._finalize()  # the base class's own test, then its chunk closed as it does
