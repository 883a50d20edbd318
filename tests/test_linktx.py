"""The sending end of an impaired realtime link (``bus/links/linktx.py``), on an injected clock:
each copy is sent at its due time, in due order, lost ones counted, and a sleep for a due
time ends early by what the sleeps overslept by, then spins to it."""

from __future__ import annotations

from collections import Counter

import pytest

from forcerig.bus.links.impair import Impairer, LinkImpairment
from forcerig.bus.links.linkrx import stamps_arrivals, wall_impairer
from forcerig.bus.links.linktx import Egress

MS = 1_000_000


class FakeClock:
    """A monotonic clock that a sleep advances by what it asked plus an oversleep."""

    def __init__(self, overslept_ns: int = 0) -> None:
        self.t = 0
        self.overslept_ns = overslept_ns
        self.sleeps: list[float] = []

    def now(self) -> int:
        self.t += 100  # every look at the clock costs 100 ns (a spin makes progress)
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += round(s * 1e9) + self.overslept_ns


def _egress(clock: FakeClock, **imp: float) -> tuple[Egress[str], list[tuple[int, str]]]:
    sent: list[tuple[int, str]] = []
    eg: Egress[str] = Egress(Counter(), clock.now, clock.sleep)
    eg.add("state", Impairer(LinkImpairment(**imp), 7, "state"),
           lambda item: sent.append((clock.t, item)))
    return eg, sent


def test_a_held_copy_goes_when_it_is_due_and_not_before() -> None:
    clock = FakeClock()
    eg, sent = _egress(clock, delay=0.002)
    eg.offer("state", 0, "s0", 0)
    eg.offer("state", 1, "s1", 1 * MS)
    assert eg.release(1 * MS) == 0 and sent == []
    assert eg.next_due_ns == 2 * MS
    assert eg.release(2 * MS) == 1 and [s for _, s in sent] == ["s0"]
    assert eg.release(10 * MS) == 1 and [s for _, s in sent] == ["s0", "s1"]


def test_a_sleep_for_due_times_sends_each_on_time_and_learns_its_lead() -> None:
    clock = FakeClock(overslept_ns=60_000)  # every sleep wakes 60 us late
    eg, sent = _egress(clock, delay=0.0015)
    for i in range(40):  # one state a ms, each due 1.5 ms after
        eg.offer("state", i, f"s{i}", i * MS)
    eg.sleep_releasing(45 * MS)
    assert [s for _, s in sent] == [f"s{i}" for i in range(40)]
    late = eg.lateness_ns["state"]
    assert late[0] >= 0
    # once it has learnt how long its sleeps overshoot, it wakes before and spins
    assert max(late[10:]) < 1_000
    assert eg.lead_ns == pytest.approx(60_000 + 10_000, abs=1_000)  # p99 oversleep + 10 us
    assert eg.figures()["state_release_late_p99_us"] < 30


def test_lost_copies_are_counted_and_what_is_held_at_the_end_too() -> None:
    clock = FakeClock()
    eg, _ = _egress(clock, delay=0.001, loss=1.0)
    eg.offer("state", 3, "s3", 0)
    assert eg.counters["state_lost"] == 1 and eg.next_due_ns is None
    eg2, _ = _egress(clock, delay=0.5)
    eg2.offer("state", 1, "s1", 0)
    eg2.close()
    assert eg2.counters["state_in_flight_at_end"] == 1


def test_the_plants_links_are_not_impaired_again_at_their_receivers() -> None:
    imp = Impairer(LinkImpairment(delay=0.002), 1, "state")
    assert wall_impairer("state", imp) is None and wall_impairer("truth", imp) is None
    assert wall_impairer("command", imp) is imp and wall_impairer("can", imp) is imp
    delayed = LinkImpairment(delay=0.002)
    assert not stamps_arrivals("state", delayed, lockstep=False)
    assert stamps_arrivals("command", delayed, lockstep=False)
    assert not stamps_arrivals("command", delayed, lockstep=True)


def test_a_duplicate_goes_twice() -> None:
    clock = FakeClock()
    eg, sent = _egress(clock, delay=0.001, duplicate=1.0)
    eg.offer("state", 5, "s5", 0)
    eg.release(1 * 10**9)
    assert [s for _, s in sent] == ["s5", "s5"]
