"""The receiving end of an impaired link: when each message becomes usable, and whether.

:mod:`bus.impair` says what the network does to message ``i`` of a link; this module
applies it where the message is received, so that the figures the receiver logs (its
arrival stamps) include the impairment:

- :class:`StepLink`, under the lockstep clock: a message sent at plant step ``s`` is
  usable from step ``s + d`` (``d`` whole steps, :meth:`Impairer.fate_steps`), or never
  if lost. The loop asks, once per step, what is due; the answer is a function of the
  seed and the message numbers only, so runs replay exactly.
- :class:`WallLink`, under the realtime clock: each delivered copy is handed on after
  its delay in wall time by a :class:`DelayLine`, on top of the real transport.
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
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from bus.impair import DelayLine, Impairer, LinkImpairment

T = TypeVar("T")


class _Sequenced(Protocol):
    @property
    def seq(self) -> int: ...


M = TypeVar("M", bound=_Sequenced)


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


class WallLink(Generic[T]):
    """Realtime receiving end: hands each copy of a message on after its delay.

    Without an impairer, ``offer`` calls ``deliver`` at once (no thread). Otherwise a
    :class:`DelayLine` thread calls ``deliver(item, recv_ns)`` at the copy's release
    time, with ``recv_ns`` the release instant (so the log's arrival stamps include the
    impairment). Lost messages are counted in ``counters[f"{link}_lost"]``.
    """

    def __init__(self, link: str, impairer: Impairer | None,
                 deliver: Callable[[T, int], None], counters: Counter[str]) -> None:
        self.link = link
        self.impairer = impairer
        self.counters = counters
        self._deliver = deliver
        self.line: DelayLine | None = None
        if impairer is not None:
            self.line = DelayLine(self._release, name=f"link-{link}")

    def _release(self, item: object) -> None:
        self._deliver(item, time.monotonic_ns())  # type: ignore[arg-type]

    def offer(self, index: int, item: T, recv_ns: int) -> None:
        """Pass message ``index`` on now, later, twice or never, by its fate."""
        if self.impairer is None or self.line is None:
            self._deliver(item, recv_ns)
            return
        fates = self.impairer.fate(index)
        if not fates:
            self.counters[f"{self.link}_lost"] += 1
        for d in fates:
            self.line.put(item, d)  # type: ignore[arg-type]

    def close(self) -> None:
        """Stop the delay thread; what is still in flight is dropped (and counted)."""
        if self.line is not None:
            self.line.close()
            self.counters[f"{self.link}_in_flight_at_end"] += self.line.dropped
            self.counters[f"{self.link}_deliver_errors"] += self.line.errors


@dataclass
class ReceivingEnd(Generic[M]):
    """One message link's receiving end: its freshness filter and both clocks' ends."""

    fresh: Freshness
    steps: StepLink[tuple[M, int]]  # lockstep: (message, recv_ns) by the step it is due
    wall: WallLink[M]  # realtime: hands fresh messages to ``deliver`` after their delay


def receiving_end(link: str, imp: LinkImpairment, seed: int, dt: float, lockstep: bool,
                  deliver: Callable[[M, int], None], counters: Counter[str]
                  ) -> ReceivingEnd[M]:
    """Build a link's receiving end; in realtime only fresh messages (by seq) are delivered.

    Under lockstep the caller offers messages to ``steps`` and checks what is due with
    ``fresh`` itself; the wall end then passes messages through untouched.
    """
    impairer = make_impairer(imp, seed, link)
    fresh = Freshness(link, counters)

    def fresh_only(msg: M, recv_ns: int) -> None:
        if fresh.accept(msg.seq):  # older than one already used: never used
            deliver(msg, recv_ns)

    wall: WallLink[M] = WallLink(link, None if lockstep else impairer, fresh_only, counters)
    return ReceivingEnd(fresh, StepLink(link, impairer, dt, counters), wall)
