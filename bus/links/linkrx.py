"""The receiving end of an impaired link: when each message becomes usable, and whether.

:mod:`bus.links.impair` says what the network does to message ``i`` of a link; this module
applies it where the message is received, so that the figures the receiver logs (its
arrival stamps) include the impairment:

- :class:`StepLink`, under the lockstep clock: a message sent at plant step ``s`` is
  usable from step ``s + d`` (``d`` whole steps, :meth:`Impairer.fate_steps`), or never
  if lost. The loop asks, once per step, what is due; the answer is a function of the
  seed and the message numbers only, so runs replay exactly.
- :class:`DueLine`, under the realtime clock: each delivered copy is due at its arrival
  in the receiving process plus its delay in wall time, on top of the real transport,
  and is taken by the receiver's loop on its own thread once due.
- :class:`WallInput`, what a realtime loop reads: the fresh messages of its inbox, taken
  on the loop's thread, straight when the link is perfect, through the link's
  :class:`DueLine` when it is impaired (no thread, no lock either way).
- :class:`Freshness`: what a real controller does with what arrives -- a message older
  than the newest one already used (reordered) or the same again (duplicated) is
  counted and dropped, never used as fresh.

Message 0 of every link is never impaired under lockstep: it is the start-up handshake
(the plant's initial state, the sensor's first reading), without which a delayed link
would have nothing at all to hold at step 0.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from forcerig.bus.links.impair import Impairer, LinkImpairment
from forcerig.bus.links.linktx import EGRESS_LINKS

T = TypeVar("T")


class _Sequenced(Protocol):
    @property
    def seq(self) -> int: ...


M = TypeVar("M", bound=_Sequenced)


class _Inbox(Protocol[M]):  # bus.runtime.node.Inbox
    def poll(self) -> Iterable[tuple[M, int]]: ...
    def wait(self, timeout: float | None = None) -> tuple[M, int] | None: ...


def make_impairer(imp: LinkImpairment, seed: int, link: str) -> Impairer | None:
    """An :class:`Impairer` for the link, or None when the link is perfect."""
    return None if imp.is_identity else Impairer(imp, seed, link)


class Freshness:
    """Accept only messages newer than the newest accepted; count the rest.

    ``counters[f"{link}_out_of_order"]`` counts messages older than the newest used,
    ``counters[f"{link}_duplicates"]`` the same message again.
    """

    def __init__(self, link: str, counters: Counter[str]) -> None:
        self.link = link
        self.counters = counters
        self.newest = -1

    def accept(self, index: int) -> bool:
        """Whether message ``index`` is fresh (and is now the newest)."""
        if index > self.newest:
            self.newest = index
            return True
        kind = "duplicates" if index == self.newest else "out_of_order"
        self.counters[f"{self.link}_{kind}"] += 1
        return False


class StepLink(Generic[T]):
    """Lockstep receiving end: items become due at whole plant steps, in arrival order.

    ``offer(index, sent_step, item)`` once per message received from the transport
    (which, under lockstep, delivers everything in order); ``due(step)`` returns the
    items usable by ``step`` and not returned before, earliest arrival first (ties in
    the order offered). Lost messages are counted in ``counters[f"{link}_lost"]``.
    """

    def __init__(self, link: str, impairer: Impairer | None, dt: float,
                 counters: Counter[str]) -> None:
        self.link = link
        self.impairer = impairer
        self.dt = dt
        self.counters = counters
        self._heap: list[tuple[int, int, T]] = []
        self._order = itertools.count()

    def offer(self, index: int, sent_step: int, item: T) -> None:
        """Schedule message ``index``, sent at ``sent_step``, by its fate."""
        if self.impairer is None or index == 0:
            fates: tuple[int, ...] = (0,)
        else:
            fates = self.impairer.fate_steps(index, self.dt)
        if not fates:
            self.counters[f"{self.link}_lost"] += 1
        for d in fates:
            heapq.heappush(self._heap, (sent_step + d, next(self._order), item))

    def due(self, step: int) -> list[T]:
        """Items usable at ``step`` (arrival <= step), earliest first."""
        out = []
        while self._heap and self._heap[0][0] <= step:
            out.append(heapq.heappop(self._heap)[2])
        return out

    @property
    def pending(self) -> int:
        """Messages (copies) still in flight."""
        return len(self._heap)


class DueLine(Generic[T]):
    """Realtime receiving end of an impaired link, released on the receiver's own thread.

    ``offer(index, item, arrived_ns)`` schedules each copy of message ``index`` by its fate
    (:meth:`Impairer.fate`): due at its arrival in this process plus its delay, never
    earlier; ``due(now_ns)`` pops what is due, as ``(item, due_ns)`` in due order, and
    ``next_due_ns`` says when the next copy is. No thread of its own: the loop that reads
    the link takes what is due when it looks (a paced loop at its step) or sleeps until
    the next due time (a loop that waits for its input), so a copy is never handed over
    between threads. The stamp of a copy is its due time, the instant the emulated network
    delivers it to the process; how long it then waits for the loop is the loop's.
    (A delay thread and a pump thread, each waking for every message and handing it on
    under the GIL, made a set 2 ms ~2.4 ms.) Lost messages are counted in
    ``counters[f"{link}_lost"]``, copies still in flight at :meth:`close` in
    ``counters[f"{link}_in_flight_at_end"]``.
    """

    def __init__(self, link: str, impairer: Impairer, counters: Counter[str]) -> None:
        self.link = link
        self.impairer = impairer
        self.counters = counters
        self._heap: list[tuple[int, int, T]] = []
        self._order = itertools.count()

    def offer(self, index: int, item: T, arrived_ns: int) -> None:
        """Schedule message ``index`` (arrived at ``arrived_ns``): now, later, twice or never."""
        fates = self.impairer.fate(index)
        if not fates:
            self.counters[f"{self.link}_lost"] += 1
        for d in fates:
            heapq.heappush(self._heap, (arrived_ns + round(d * 1e9), next(self._order), item))

    def due(self, now_ns: int) -> list[tuple[T, int]]:
        """Every copy due by ``now_ns``, with its due time, earliest first."""
        heap, out = self._heap, []
        while heap and heap[0][0] <= now_ns:
            due_ns, _, item = heapq.heappop(heap)
            out.append((item, due_ns))
        return out

    @property
    def next_due_ns(self) -> int | None:
        """When the next copy is due (monotonic ns); None when none is in flight."""
        return self._heap[0][0] if self._heap else None

    def close(self) -> None:
        """What is still in flight is dropped, as a network that goes down loses it."""
        self.counters[f"{self.link}_in_flight_at_end"] += len(self._heap)
        self._heap.clear()


class WallInput(Generic[M]):
    """The realtime end of a link as a loop reads it: fresh messages, after the impairment.

    ``take()`` returns (never blocking) and ``next()`` waits for (until ``timeout`` s or a
    stop) the fresh messages delivered since the last call, oldest first, each as
    ``(message, recv_ns)``: its arrival in this process, or, on an impaired link, the time
    the link's :class:`DueLine` made it due. A message older than the newest one
    delivered, or the same again, is counted by ``fresh`` and never returned. All on the
    loop's own thread.
    """

    def __init__(self, inbox: _Inbox[M], fresh: Freshness, link: str,
                 impairer: Impairer | None, counters: Counter[str],
                 stop: threading.Event) -> None:
        self.inbox = inbox
        self.fresh = fresh
        self.stop = stop
        self.line: DueLine[M] | None = None
        if impairer is not None:
            self.line = DueLine(link, impairer, counters)

    def _admit(self, got: Iterable[tuple[M, int]]) -> None:
        assert self.line is not None
        for msg, arrived in got:
            self.line.offer(msg.seq, msg, arrived)

    def _released(self) -> list[tuple[M, int]]:
        assert self.line is not None
        return [m for m in self.line.due(time.monotonic_ns()) if self.fresh.accept(m[0].seq)]

    # -- what the loop calls -------------------------------------------------------------
    def take(self) -> list[tuple[M, int]]:
        """Fresh messages delivered since the last call (maybe none); never blocks."""
        if self.line is not None:
            self._admit(self.inbox.poll())
            return self._released()
        return [m for m in self.inbox.poll() if self.fresh.accept(m[0].seq)]

    def next(self, timeout: float | None = None) -> list[tuple[M, int]]:
        """Like :meth:`take`, but waits for at least one message (empty after a stop/timeout).

        On an impaired link it sleeps until the next copy is due, so a copy is taken when it
        is due, not at a poll's tick (a message that arrives meanwhile is due later, by the
        link's delay, unless its jitter puts it before: then it is late by at most that).
        """
        end = None if timeout is None else time.monotonic() + timeout
        while not self.stop.is_set():
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                break
            if self.line is not None:
                got = self.take()
                if got:
                    return got
                nxt = self.line.next_due_ns
                if nxt is not None:  # sleep to the due time (what arrives meanwhile is
                    # due later by the link's own delay, but for its jitter)
                    due_in = max(0.0, (nxt - time.monotonic_ns()) / 1e9)
                    time.sleep(due_in if left is None else min(due_in, left))
                    continue
                first = self.inbox.wait(left)
                if first is not None:
                    self._admit([first, *self.inbox.poll()])
                continue
            first = self.inbox.wait(left)
            got = [] if first is None else [first, *self.inbox.poll()]
            got = [m for m in got if self.fresh.accept(m[0].seq)]
            if got:
                return got
        return []

    def close(self) -> None:
        """The link's end: what is in flight is dropped and counted."""
        if self.line is not None:
            self.line.close()


@dataclass
class ReceivingEnd(Generic[M]):
    """One message link's receiving end: its freshness filter and both clocks' ends.

    Under lockstep it is also the zero-order hold every node applies to its input: the
    transport's messages are :meth:`offer` ed with the step each is due at, and
    :meth:`hold` gives, at a step, the newest fresh one due by then -- the one held
    before when none is (counted in ``counters[reused]``).
    """

    fresh: Freshness
    steps: StepLink[tuple[M, int]]  # lockstep: (message, recv_ns) by the step it is due
    wall: WallInput[M] | None  # realtime: what the loop reads (None under lockstep)
    counters: Counter[str] | None = None
    reused: str = ""  # the counter of steps that reuse the held message
    held: tuple[M, int] | None = None  # lockstep: the (message, recv_ns) in force

    def offer(self, got: tuple[M, int], due_step: int) -> None:
        """Lockstep: a message from the transport, usable from ``due_step`` (+ the link's
        delay, by its fate)."""
        self.steps.offer(got[0].seq, due_step, got)

    def hold(self, step: int) -> bool:
        """Lockstep: make the newest fresh message due by ``step`` the one held; whether
        one was (False: the one held before is used again, and counted)."""
        new = False
        for got in self.steps.due(step):
            if self.fresh.accept(got[0].seq):
                self.held, new = got, True
        if not new and self.held is not None and self.counters is not None and self.reused:
            self.counters[self.reused] += 1
        return new

    def close(self) -> None:
        """Stop the realtime end's threads, if any."""
        if self.wall is not None:
            self.wall.close()


def receiving_end(link: str, imp: LinkImpairment, seed: int, dt: float, lockstep: bool,
                  inbox: _Inbox[M], counters: Counter[str], stop: threading.Event,
                  reused: str = "") -> ReceivingEnd[M]:
    """Build a link's receiving end over ``inbox``.

    Under lockstep the caller takes messages from the inbox, :meth:`~ReceivingEnd.offer` s
    them and takes what is due with :meth:`~ReceivingEnd.hold` (a step that reuses the
    held message counts in ``counters[reused]``); in realtime it reads ``wall``.
    """
    impairer = make_impairer(imp, seed, link)
    fresh = Freshness(link, counters)
    wall = None if lockstep else WallInput(inbox, fresh, link, wall_impairer(link, impairer),
                                           counters, stop)
    return ReceivingEnd(fresh, StepLink(link, impairer, dt, counters), wall, counters, reused)


def wall_impairer(link: str, impairer: Impairer | None) -> Impairer | None:
    """The impairment a realtime receiving end applies: none on the links impaired at
    their sender (``bus.links.linktx.EGRESS_LINKS``: the plant's), the link's own on the rest."""
    return None if link in EGRESS_LINKS else impairer


def stamps_arrivals(link: str, imp: LinkImpairment, lockstep: bool) -> bool:
    """Whether a realtime receiver must stamp each arrival of ``link``: its impairment makes
    a copy due at its arrival plus its delay."""
    return not lockstep and not imp.is_identity and link not in EGRESS_LINKS
