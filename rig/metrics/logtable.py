"""One topic of a log held as columns: a sequence of messages at a fraction of the memory.

``read_log`` used to keep every message as the dict ``json.loads`` gives: ~1.7 KB each,
622 MB of RSS for a 60 s lockstep log (370k messages) and 5.3 GB for a 390 s realtime
soak. A :class:`Table` keeps each field as one numpy column instead (a vector field as a
2-D array), ~200 bytes a state, and still reads as the messages did: ``len``, iteration,
indexing and slicing give :class:`Row` mappings whose values are the very Python values
the JSON decoded to (``float``, ``int``, ``bool``, ``str``, lists of them), so every figure
computed from a log is the same to the last digit. :meth:`Table.column` hands a field to
numpy without a Python loop, for the analyses that read a field of every message.

The messages are decoded a batch at a time (msgspec, one JSON array of ``BATCH``
payloads); a field whose values are not all of one JSON kind (a ``null`` among floats, a
list of uneven length, ints among floats) is kept as a Python list, and a topic whose
messages do not all have the same fields, or that holds fewer than ``SMALL`` messages
(events, stats), as the list of dicts it was.
"""

from __future__ import annotations

import ctypes
import itertools
import json
import operator
import sys
import typing
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from typing import Any, overload

import msgspec
import numpy as np

BATCH = 4096  # payloads decoded in one call
SMALL = 256  # a topic with fewer messages stays a list of dicts

_DECODE = msgspec.json.Decoder().decode


def _as_array(payloads: list[bytes]) -> bytes:
    """Messages' JSON as one JSON array, decoded in one call."""
    return b"[" + b",".join(payloads) + b"]"


def decode(data: bytes) -> Any:
    """One JSON message of a log, as ``json.loads`` gives it, in a fifth of its time
    (msgspec: 3.3 against 18 us a message). JSON that msgspec refuses but ``json`` takes
    (a bare ``NaN``) is read by ``json``; a ValueError means neither can read it."""
    try:
        return _DECODE(data)
    except msgspec.DecodeError:
        return json.loads(data)


Column = np.ndarray | list[Any]


def _column(values: list[Any]) -> Column:
    """The values of one field as a numpy column if they are all of one JSON kind (and a
    list field all of one length), else as the list itself. (The kinds are checked with
    ``map(type, ...)`` into a set: a C loop, not a Python one per value.)"""
    kinds = set(map(type, values))
    if len(kinds) != 1:
        return values
    kind = kinds.pop()
    if kind is float:
        return np.array(values, dtype=np.float64)
    if kind is bool:
        return np.array(values, dtype=np.bool_)
    if kind is int:
        try:
            return np.array(values, dtype=np.int64)
        except OverflowError:
            return values
    if kind is list and len(set(map(len, values))) == 1 and values[0]:
        inner = set(map(type, itertools.chain.from_iterable(values)))
        if inner == {float}:
            return np.array(values, dtype=np.float64)
        if inner == {int}:
            try:
                return np.array(values, dtype=np.int64)
            except OverflowError:
                return values
    if kind is str:
        return _strings(values)
    return values


def _typed(dtype: Any) -> Any:
    """A column of values msgspec has checked to be of one type (a list field: of one
    element type; uneven lengths stay a list). Integers are kept in the narrowest of
    uint8, int16, int32 and int64 that holds the batch exactly (a CAN frame's bytes in
    one byte each, not eight)."""
    def convert(values: list[Any]) -> Column:
        try:
            a = np.array(values, dtype=dtype)
        except (ValueError, OverflowError):
            return values
        return _narrow(a) if dtype is np.int64 else a
    return convert


_INTS = (np.uint8, np.int16, np.int32)


def _narrow(a: np.ndarray) -> np.ndarray:
    """``a`` (int64) in the narrowest integer type that holds its values exactly."""
    if not a.size:
        return a
    lo, hi = int(a.min()), int(a.max())
    for t in _INTS:
        info = np.iinfo(t)
        if info.min <= lo and hi <= info.max:
            return a.astype(t)
    return a


def _strings(values: list[Any]) -> Column:
    """A column of strings, each kept once (``mode``, ``status``: a few values, many times)."""
    return list(map(sys.intern, values))


def _converters(kind: type[msgspec.Struct]) -> dict[str, Any]:
    """Per field of a message type, how a batch of its values becomes a column."""
    out: dict[str, Any] = {}
    for f in msgspec.structs.fields(kind):
        t = f.type
        while typing.get_origin(t) is typing.Annotated:
            t = typing.get_args(t)[0]
        inner = typing.get_args(t)[0] if typing.get_origin(t) is list else None
        out[f.name] = (_typed(np.float64) if float in (t, inner) else
                       _typed(np.int64) if int in (t, inner) else
                       _typed(np.bool_) if t is bool else
                       _strings if t is str else list)
    return out


def _fits(batch: Column, column: Column) -> bool:
    """A batch can be written into a full-length column: the same shape per message and
    the same kind of value (integers of any width: the column is widened to take them),
    or lists both (a column of strings)."""
    if isinstance(batch, list) or isinstance(column, list):  # strings: a list's slice
        return isinstance(batch, list) and isinstance(column, list)
    if batch.shape[1:] != column.shape[1:]:
        return False
    if batch.dtype.kind in "iu" and column.dtype.kind in "iu":
        return True
    return batch.dtype == column.dtype


def _join(parts: list[Column]) -> Column:
    """One column from its batches: numpy if every batch is numpy of one dtype and shape."""
    if all(isinstance(p, np.ndarray) for p in parts):
        arrays: list[np.ndarray] = parts  # type: ignore[assignment]
        same = len({(a.dtype, a.shape[1:]) for a in arrays}) == 1
        ints = len({a.shape[1:] for a in arrays}) == 1 and all(
            a.dtype.kind in "iu" for a in arrays)  # batches narrowed apart: joined exactly
        if same or ints:
            return arrays[0] if len(arrays) == 1 else np.concatenate(
                arrays, dtype=None if same else np.int64)
    out: list[Any] = []
    for p in parts:
        out += p.tolist() if isinstance(p, np.ndarray) else p
    return out


def _malloc_trim() -> Any:
    try:
        return ctypes.CDLL(None).malloc_trim  # glibc's
    except (OSError, AttributeError):
        return None


_TRIM = _malloc_trim()


def release_freed() -> None:
    """Give the C heap's free memory back to the system (glibc's ``malloc_trim``): a
    batch's decoded messages, freed once they are columns, left the heap in pieces the
    allocator kept, ~30 MB of a 60 s log's peak RSS. A no-op where there is no glibc."""
    if _TRIM is not None:
        _TRIM(0)


class Row(Mapping[str, Any]):
    """One message of a :class:`Table`: its fields, as the JSON decoded them."""

    __slots__ = ("_i", "_t")

    def __init__(self, table: Table, i: int) -> None:
        self._t = table
        self._i = i

    def __getitem__(self, name: str) -> Any:
        v = self._t.cols[name][self._i]
        return v.tolist() if isinstance(v, np.ndarray | np.generic) else v

    def __iter__(self) -> Iterator[str]:
        return iter(self._t.cols)

    def __len__(self) -> int:
        return len(self._t.cols)

    def __repr__(self) -> str:
        return repr(dict(self))


class Table(Sequence[Mapping[str, Any]]):
    """The messages of one topic, field by field (see the module's doc)."""

    def __init__(self, cols: dict[str, Column], n: int) -> None:
        self.cols = cols
        self.n = n

    def __len__(self) -> int:
        return self.n

    @overload
    def __getitem__(self, i: int) -> Row: ...
    @overload
    def __getitem__(self, i: slice) -> Table: ...
    def __getitem__(self, i: int | slice) -> Row | Table:
        if isinstance(i, slice):
            idx = range(self.n)[i]
            if idx.step == 1:
                return Table({k: c[idx.start:idx.stop] for k, c in self.cols.items()}, len(idx))
            return Table({k: c[i] for k, c in self.cols.items()}, len(idx))
        if not -self.n <= i < self.n:
            raise IndexError(i)
        return Row(self, i % self.n)

    def __iter__(self) -> Iterator[Row]:
        return (Row(self, i) for i in range(self.n))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence) or len(other) != self.n:
            return False
        return all(dict(a) == dict(b) for a, b in zip(self, other, strict=True))

    __hash__ = None  # type: ignore[assignment]

    def column(self, name: str, dtype: Any = None) -> np.ndarray:
        """Field ``name`` of every message as one numpy array (a vector field 2-D).

        Integers come in the narrowest exact type (uint8 ... int64): give ``np.int64`` as
        ``dtype`` before doing arithmetic on them, or it may overflow."""
        c = self.cols[name]
        return np.asarray(c, dtype=dtype)


def column(msgs: Sequence[Mapping[str, Any]], name: str, dtype: Any = None) -> np.ndarray:
    """Field ``name`` of every message, as a numpy array: a Table's column as it is, a
    list of dicts' gathered."""
    if isinstance(msgs, Table):
        return msgs.column(name, dtype)
    return np.asarray([m[name] for m in msgs], dtype=dtype)


def projected(kind: type[msgspec.Struct], keep: Collection[str]) -> type[msgspec.Struct]:
    """``kind`` with only the fields named in ``keep`` (in ``kind``'s order, with their
    types and defaults): decoding into it reads the others past without making them, so
    a reader that needs a few fields of a large message pays for those alone."""
    fields = []
    for f in msgspec.structs.fields(kind):
        if f.name not in keep:
            continue
        if f.default is not msgspec.NODEFAULT:
            fields.append((f.name, f.type, f.default))
        elif f.default_factory is not msgspec.NODEFAULT:
            fields.append((f.name, f.type, msgspec.field(default_factory=f.default_factory)))
        else:
            fields.append((f.name, f.type))
    return msgspec.defstruct(kind.__name__, fields, frozen=True)


class TableBuilder:
    """Gathers one topic's payloads and builds its :class:`Table` (or list of dicts).

    ``keep``: the fields to keep (None: all). The rest of each message is read past, not
    made: a reader that needs few fields (``forcerig analyse``) holds those alone.
    ``tap``: (fields, a callable) -- each batch's columns of ``keep`` and these fields go
    to the callable, with the batch's length, as they are decoded; the fields not in
    ``keep`` are then let go. A fold of a topic (``rig.metrics.canfold``) reads it so
    without the topic being held.
    """

    def __init__(self, kind: type[msgspec.Struct] | None = None, expect: int = 0,
                 keep: Collection[str] | None = None,
                 tap: tuple[Collection[str], Callable[[dict[str, Column], int], None]]
                 | None = None) -> None:
        tapped = frozenset(tap[0]) if tap is not None else frozenset()
        self._tap = tap[1] if tap is not None else None
        #: the tapped fields the table does not keep: decoded, handed over, let go
        self._drop = frozenset() if keep is None else tapped - frozenset(keep)
        if keep is not None:
            keep = frozenset(keep) | tapped
        self._keep = None if keep is None else frozenset(keep)
        if kind is not None and keep is not None:
            kind = projected(kind, keep)
        #: the topic's message type, if known: a batch is decoded into it (twice as fast
        #: as into dicts), and into dicts if it does not fit (a null, a field missing)
        self._decoder = None if kind is None else msgspec.json.Decoder(list[kind])  # type: ignore[valid-type]
        self._fields = () if kind is None else kind.__struct_fields__
        self._stored = tuple(f for f in self._fields if f not in self._drop)
        self._convert = {} if kind is None else _converters(kind)
        self._pending: list[bytes] = []
        self._parts: dict[str, list[Column]] = {}
        self._rows: list[dict[str, Any]] | None = None  # the topic fell back to dicts
        self._keys: tuple[str, ...] | None = None
        self._n_cols = 0  # messages held in the columns' batches
        #: the topic's message count, if the file's summary says it: the columns are then
        #: made at their full length once and the batches written into them (``_full``),
        #: instead of joined at the end. Joining held every batch and the joined column at
        #: once, and left the allocator's heap in pieces: ~40 MB of a 60 s log's peak.
        self._expect = expect
        self._full: dict[str, Column] | None = None
        self._added = 0  # payloads added, readable or not
        self.dropped: list[int] = []  # the unreadable ones, by their place among them

    def extend(self, payloads: list[bytes]) -> None:
        """Messages' JSON, in order (decoded a batch at a time)."""
        self._pending += payloads
        self._added += len(payloads)
        if len(self._pending) >= BATCH:
            self._flush()
            release_freed()

    def _decoded(self) -> list[Any]:
        batch, self._pending = self._pending, []
        try:
            return list(_DECODE(_as_array(batch)))
        except msgspec.DecodeError:  # one of them is not msgspec's JSON: each on its own
            out = []
            first = self._added - len(batch)
            for i, p in enumerate(batch):
                try:
                    out.append(decode(p))
                except ValueError:
                    self.dropped.append(first + i)  # unreadable: left out, as it always was
            return out

    def _flush(self) -> None:
        if self._decoder is not None and self._rows is None and self._pending:
            try:
                structs = self._decoder.decode(_as_array(self._pending))
            except (msgspec.DecodeError, msgspec.ValidationError):
                pass  # as dicts, below
            else:
                self._pending = []
                if self._keys in (None, self._stored):
                    self._keys = self._stored
                    batch = {k: self._convert[k](list(map(operator.attrgetter(k), structs)))
                             for k in self._fields}
                    self._add_columns(self._tapped(batch, len(structs)), len(structs))
                    return
                rows = [msgspec.structs.asdict(m) for m in structs]
                self._rows = self._as_rows() + self._tapped_rows(rows)
                return
        msgs = self._decoded()
        if not msgs:
            return
        if (keep := self._keep) is not None:
            msgs = [{k: v for k, v in m.items() if k in keep} if type(m) is dict else m
                    for m in msgs]
        msgs = self._tapped_rows(msgs)
        if self._rows is not None:
            self._rows += msgs
            return
        keys = tuple(msgs[0]) if isinstance(msgs[0], dict) else None
        if keys is None or (self._keys is not None and keys != self._keys) or not all(
                type(m) is dict and tuple(m) == keys for m in msgs):
            self._rows = self._as_rows() + msgs
            return
        self._keys = keys
        self._add_columns({k: _column([m[k] for m in msgs]) for k in keys}, len(msgs))

    def _tapped(self, batch: dict[str, Column], n: int) -> dict[str, Column]:
        """A batch's columns handed to the tap; those the table keeps."""
        if self._tap is None:
            return batch
        self._tap(batch, n)
        return {k: v for k, v in batch.items() if k not in self._drop}

    def _tapped_rows(self, msgs: list[Any]) -> list[Any]:
        """Decoded messages (dicts, or any JSON value) handed to the tap as columns (a
        field a message lacks: None); the messages as the table keeps them."""
        if self._tap is None:
            return msgs
        dicts = [m if type(m) is dict else {} for m in msgs]
        fields = self._keep if self._keep is not None else {k for m in dicts for k in m}
        self._tap({k: [m.get(k) for m in dicts] for k in fields}, len(msgs))
        drop = self._drop
        return [{k: v for k, v in m.items() if k not in drop} if type(m) is dict else m
                for m in msgs] if drop else msgs

    def _add_columns(self, batch: dict[str, Column], n: int) -> None:
        """A batch's columns: into the full-length columns while they fit, else kept."""
        at = self._n_cols
        full = self._full
        fits = self._expect and at + n <= self._expect
        if fits and full is None and at == 0:
            # a list column (strings: ``mode``) is a list of the full length too: joining a
            # topic's batches held them and the joined columns at once (0.13 GB of a
            # 20-minute run's states)
            full = self._full = {
                k: np.empty((self._expect, *c.shape[1:]), c.dtype) if isinstance(c, np.ndarray)
                else [None] * self._expect for k, c in batch.items()}
        if fits and full is not None and all(
                k in full and _fits(c, full[k]) for k, c in batch.items()):
            for k, c in batch.items():
                col = full[k]
                if isinstance(col, list):
                    col[at:at + n] = c
                    continue
                if not np.can_cast(c.dtype, col.dtype):  # type: ignore[union-attr]
                    # wider integers than the batches before: the column is widened once
                    col = full[k] = col.astype(np.result_type(col, c))
                col[at:at + n] = c
        else:
            if full is not None:  # no longer fits: what is written becomes a batch
                self._parts = {k: [a[:at]] for k, a in full.items()}
                self._full = None
            for k, c in batch.items():
                self._parts.setdefault(k, []).append(c)
        self._n_cols = at + n

    def _as_rows(self) -> list[Any]:
        t = self._table()
        self._parts = {}
        return [dict(r) for r in t] if t is not None else []

    def _table(self) -> Table | None:
        if self._keys is None:
            return None
        if self._full is not None:
            n = self._n_cols
            cols = {k: a if n == len(a) else a[:n] if n > len(a) // 2 else a[:n].copy()
                    for k, a in self._full.items()}
            self._full = None
            return Table(cols, n)
        cols = {}
        while self._parts:  # each column's batches freed as it is joined: one at a time
            k = next(iter(self._parts))
            cols[k] = _join(self._parts.pop(k))
        return Table({k: cols[k] for k in self._keys}, self._n_cols)

    @property
    def kept(self) -> list[int]:
        """The places (among the payloads added) of the messages that were readable."""
        gone = set(self.dropped)
        return [i for i in range(self._added) if i not in gone]

    def build(self) -> Table | list[Any]:
        """The topic's messages: a Table, or a list of dicts if it is small or uneven."""
        self._flush()
        if self._rows is not None:
            return self._rows
        t = self._table()
        if t is None:
            return []
        return [dict(r) for r in t] if t.n < SMALL else t


class Index:
    """Messages by a key field, the last one of each key winning (as a dict built from
    them in order does): :meth:`find` looks many keys up at once."""

    def __init__(self, keys: np.ndarray) -> None:
        keys = np.asarray(keys, dtype=np.int64)
        #: the keys as they came, if they came in increasing order (a topic's seqs, as a
        #: rule): each is its own message's, and sorting them (its copies, ~50 MB for a
        #: 20-minute run's topic) is not needed; None: sorted apart
        self._ordered = keys if bool(np.all(keys[1:] > keys[:-1])) else None
        if self._ordered is not None:
            self.keys, self.at = keys, None
            return
        rev_keys, rev_first = np.unique(keys[::-1], return_index=True)
        self.keys = rev_keys
        self.at = len(keys) - 1 - rev_first  # the place of each key's last message
        # the places of each key's first message, for the dict's own order (insertion)
        self._first = np.unique(keys, return_index=True)[1]

    @property
    def ordered(self) -> bool:
        """The keys came in increasing order: each message is its key's only one."""
        return self.at is None

    def find(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(found, place) for each key of ``query``: whether a message has it, and where
        the last such message is (0 where none)."""
        query = np.asarray(query, dtype=np.int64)
        pos = np.searchsorted(self.keys, query)
        pos = np.minimum(pos, max(len(self.keys) - 1, 0))
        found = (self.keys[pos] == query) if len(self.keys) else np.zeros(len(query), bool)
        if not len(self.keys):
            return found, np.zeros(len(query), np.int64)
        return found, np.where(found, pos if self.at is None else self.at[pos], 0)

    def in_dict_order(self) -> np.ndarray:
        """The places of the messages a dict keyed so would hold, in its order: each
        key's last message, the keys in the order they first came."""
        if self.at is None:
            return np.arange(len(self.keys))
        order = np.argsort(self._first, kind="stable")
        return self.at[order]
