"""The sending end of an impaired realtime link: the message held at the sender and sent
at its due time, as netem delays it at an interface's egress.

The plant's two links (``state`` to the controller, ``truth`` to the sensor) are impaired
here in realtime, not at their receivers: the plant is the rig's paced loop, its send
stamps are its own clock's, and it is awake at every step boundary anyway. A receiver
that waits for its input stamps an arrival only once it has the GIL, and wakes for a due
time only after its timer's latency: a set 2 ms was 2.3-2.5 ms there. Here a copy's due
time is its send plus its delay (:meth:`Impairer.fate`: lost, once, or twice, with jitter
and reordering), and the loop that sends sends it when it is due (:meth:`Egress.release`,
or :meth:`Egress.sleep_releasing` to wake for it between steps), no thread of its own and
no arrival stamp. What a copy is late by at its release is kept (``lateness_ns``).

(The command link stays impaired at the plant's receiving end, ``bus.links.linkrx``: its
arrivals are stamped by the plant's session itself, and the plant takes commands at its
step. The CAN link stays at the controller's, which takes the frames due when it answers.)
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections import Counter
from collections.abc import Callable
from typing import Generic, TypeVar

from forcerig.bus.links.impair import Impairer

T = TypeVar("T")

#: ns before a due time that a sleep for it ends, at first: about a timer's wake-up latency
#: on these machines (50-100 us); then the median of what the sleeps overslept by.
LEAD_NS = 80_000
#: The longest lead (and so spin) a sleep for a due time takes, ns.
SPIN_NS = 250_000
#: The links impaired at their sender in realtime (the plant's), not at their receiver.
EGRESS_LINKS = ("state", "truth")


class Egress(Generic[T]):
    """The held copies of a sender's impaired links, each sent by its link's ``send`` when
    it is due: one heap for all of them, so that one sleep serves the earliest."""

    def __init__(self, counters: Counter[str],
                 now_ns: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.counters = counters
        self.now_ns = now_ns
        self.sleep = sleep
        self._links: dict[str, tuple[Impairer, Callable[[T], None]]] = {}
        self._heap: list[tuple[int, int, str, T]] = []
        self._order = itertools.count()
        self.lateness_ns: dict[str, list[int]] = {}  # per link: release - due, each copy
        self.overslept_ns: list[int] = []  # what each sleep for a due time overslept by
        self.lead_ns = LEAD_NS

    def add(self, link: str, impairer: Impairer, send: Callable[[T], None]) -> None:
        """Hold ``link``'s messages by ``impairer``'s fates, sent by ``send``."""
        self._links[link] = (impairer, send)
        self.lateness_ns[link] = []

    def __contains__(self, link: str) -> bool:
        return link in self._links

    def offer(self, link: str, index: int, item: T, sent_ns: int) -> None:
        """Message ``index`` of ``link``, sent at ``sent_ns``: held until each copy is due
        (or counted lost)."""
        fates = self._links[link][0].fate(index)
        if not fates:
            self.counters[f"{link}_lost"] += 1
        for d in fates:
            heapq.heappush(self._heap, (sent_ns + round(d * 1e9), next(self._order), link,
                                        item))

    @property
    def next_due_ns(self) -> int | None:
        """When the next copy is due; None when none is held."""
        return self._heap[0][0] if self._heap else None

    def release(self, now_ns: int | None = None) -> int:
        """Send every copy due by now, in due order; how many were sent."""
        now = self.now_ns() if now_ns is None else now_ns
        heap, n = self._heap, 0
        while heap and heap[0][0] <= now:
            due, _, link, item = heapq.heappop(heap)
            self.lateness_ns[link].append(self.now_ns() - due)
            self._links[link][1](item)
            n += 1
        return n

    def sleep_releasing(self, until_ns: int) -> None:
        """Until ``until_ns``, send each copy at its due time: sleep to a little before it
        (the timer's own latency, learnt), spin the rest, send; return once none is due
        before ``until_ns`` (the caller sleeps on to it)."""
        while self._heap and self._heap[0][0] < until_ns:
            due = self._heap[0][0]
            target = due - self.lead_ns
            now = self.now_ns()
            if target - now > 0:
                self.sleep((target - now) / 1e9)
                woke = self.now_ns()
                self._learn(woke - target)
                now = woke
            while now < due:  # at most the lead, and what a sleep woke early by
                now = self.now_ns()
            self.release(now)

    def _learn(self, overslept_ns: int) -> None:
        """The lead: the 99th percentile of the last 64 sleeps' oversleep, plus 10 us,
        capped at SPIN_NS. On a kernel without preemption a wake-up waits for the running
        task to reach a scheduling point: the tail, not the median, is what a sleep must
        end early by, and the spin that follows costs the difference."""
        self.overslept_ns.append(max(0, overslept_ns))
        recent = self.overslept_ns[-64:]
        if len(recent) >= 8:
            self.lead_ns = min(_pick(sorted(recent), 0.99) + 10_000, SPIN_NS)

    def close(self) -> None:
        """What is still held is dropped, as a network that goes down loses it."""
        for _, _, link, _ in self._heap:
            self.counters[f"{link}_in_flight_at_end"] += 1
        self._heap.clear()

    def figures(self) -> dict[str, float]:
        """Each link's release lateness, us: p50, p99 and max (the node's Stats values)."""
        out = {}
        for link, late in self.lateness_ns.items():
            if late:
                s = sorted(late)
                out[f"{link}_release_late_p50_us"] = _pick(s, 0.5) / 1e3
                out[f"{link}_release_late_p99_us"] = _pick(s, 0.99) / 1e3
                out[f"{link}_release_late_max_us"] = s[-1] / 1e3
        if self.overslept_ns:
            s = sorted(self.overslept_ns)
            out["egress_overslept_p50_us"] = _pick(s, 0.5) / 1e3
            out["egress_overslept_p99_us"] = _pick(s, 0.99) / 1e3
        return out


def _pick(ordered: list[int], q: float) -> int:
    """The ``q`` quantile of a sorted list (the element at that share of it)."""
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]
