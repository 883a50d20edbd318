"""The receiving ends of impaired links: when messages become usable, and what is dropped."""

from __future__ import annotations

import threading
import time
from collections import Counter
from types import SimpleNamespace
from typing import Any

import pytest

from forcerig.bus.links.impair import Impairer, LinkImpairment
from forcerig.bus.links.linkrx import DueLine, Freshness, StepLink, WallInput, make_impairer

DT = 1e-3


def test_perfect_link_has_no_impairer() -> None:
    assert make_impairer(LinkImpairment(), 1, "command") is None
    assert make_impairer(LinkImpairment(delay=1e-3), 1, "command") is not None


def test_freshness_drops_old_and_repeated_messages() -> None:
    c: Counter[str] = Counter()
    f = Freshness("state", c)
    assert [f.accept(i) for i in (0, 1, 3, 2, 3, 4)] == [True, True, True, False, False, True]
    assert c == {"state_out_of_order": 1, "state_duplicates": 1}


def test_step_link_constant_delay_shifts_every_message_but_the_first() -> None:
    c: Counter[str] = Counter()
    link: StepLink[int] = StepLink("command", make_impairer(LinkImpairment(delay=2e-3), 0,
                                                            "command"), DT, c)
    got = {}
    for k in range(10):
        link.offer(k, k, k)
        for item in link.due(k):
            got[item] = k
    # message 0 is the start-up handshake; the others arrive 2 steps after they were sent
    assert got[0] == 0
    assert all(got[i] == i + 2 for i in range(1, 8))
    assert link.pending == 2  # messages 8 and 9 still in flight


def test_step_link_partial_step_delays_round_up() -> None:
    link: StepLink[int] = StepLink("state", make_impairer(LinkImpairment(delay=1.2e-3), 0,
                                                          "state"), DT, Counter())
    link.offer(5, 5, 5)
    assert link.due(6) == []
    assert link.due(7) == [5]


def test_step_link_loss_and_duplicates_are_counted_and_match_the_impairer() -> None:
    imp = LinkImpairment(loss=0.2, duplicate=0.1)
    c: Counter[str] = Counter()
    link: StepLink[int] = StepLink("can", Impairer(imp, 3, "can"), DT, c)
    n = 5000
    delivered = Counter()
    for i in range(n):
        link.offer(i, i, i)
        for item in link.due(i):
            delivered[item] += 1
    ref = Impairer(imp, 3, "can")
    fates = [ref.fate(i) for i in range(1, n)]
    assert c["can_lost"] == sum(1 for f in fates if not f)
    assert sum(1 for v in delivered.values() if v == 2) == sum(1 for f in fates if len(f) == 2)
    assert 0.17 < c["can_lost"] / n < 0.23


def test_step_link_is_reproducible_and_seed_dependent() -> None:
    def arrivals(seed: int) -> list[int]:
        link: StepLink[int] = StepLink("command", Impairer(
            LinkImpairment(delay=2e-3, jitter=1.5e-3, jitter_dist="normal", reorder=0.05),
            seed, "command"), DT, Counter())
        out = []
        for k in range(500):
            link.offer(k, k, k)
            out += link.due(k)
        return out

    assert arrivals(1) == arrivals(1)
    assert arrivals(1) != arrivals(2)


def test_step_link_reordered_messages_are_dropped_by_freshness() -> None:
    c: Counter[str] = Counter()
    link: StepLink[int] = StepLink("state", Impairer(
        LinkImpairment(reorder=0.2, reorder_gap=3e-3), 5, "state"), DT, c)
    f = Freshness("state", c)
    used = []
    for k in range(2000):
        link.offer(k, k, k)
        used += [i for i in link.due(k) if f.accept(i)]
    assert used == sorted(used)  # never an older message after a newer one
    assert c["state_out_of_order"] > 100


def test_due_line_makes_each_copy_due_at_its_arrival_plus_its_delay() -> None:
    """Due times from the arrival stamp (not from when the loop looked), never early, in
    due order, and what is in flight at the end is counted."""
    c: Counter[str] = Counter()
    line: DueLine[int] = DueLine("command", Impairer(LinkImpairment(delay=0.002), 0,
                                                     "command"), c)
    line.offer(1, 7, 1_000_000)
    line.offer(2, 8, 1_500_000)
    assert line.next_due_ns == 3_000_000
    assert line.due(2_999_999) == []
    assert line.due(3_000_000) == [(7, 3_000_000)]  # stamped with its due time
    assert line.due(10_000_000) == [(8, 3_500_000)]
    line.offer(3, 9, 4_000_000)
    line.close()
    assert c["command_in_flight_at_end"] == 1 and line.next_due_ns is None


def test_due_line_loss_and_duplicates_are_the_impairers() -> None:
    c: Counter[str] = Counter()
    lost: DueLine[int] = DueLine("can", Impairer(LinkImpairment(loss=1.0), 0, "can"), c)
    for i in range(10):
        lost.offer(i, i, 0)
    assert lost.due(10**12) == [] and c["can_lost"] == 10
    twice: DueLine[int] = DueLine("state", Impairer(LinkImpairment(duplicate=1.0), 0,
                                                    "state"), c)
    twice.offer(1, 5, 0)
    assert [m for m, _ in twice.due(10**12)] == [5, 5]


class _Box:
    """A fake inbox: what arrived (message, arrival ns), handed out as
    bus.runtime.node.Inbox does."""

    def __init__(self) -> None:
        self.queue: list[tuple[Any, int]] = []

    def poll(self) -> Any:
        out, self.queue = self.queue, []
        return out

    def wait(self, timeout: float | None = None) -> Any:
        if not self.queue and timeout:
            time.sleep(timeout)  # nothing more will come: the timeout is all there is
        return self.queue.pop(0) if self.queue else None


def test_a_waiting_loop_takes_an_impaired_message_when_it_is_due() -> None:
    """WallInput.next on an impaired link sleeps until the copy is due and returns it with
    its due time: a 20 ms delay from the message's arrival, on the loop's own thread."""
    msg = SimpleNamespace(seq=1)
    box = _Box()
    c: Counter[str] = Counter()
    wall = WallInput(box, Freshness("state", c), "state",
                     Impairer(LinkImpairment(delay=0.02), 0, "state"), c, threading.Event())
    arrived = time.monotonic_ns()
    box.queue.append((msg, arrived))
    got = wall.next(timeout=2.0)
    woke = time.monotonic_ns()
    assert got == [(msg, arrived + 20_000_000)]
    assert woke >= arrived + 20_000_000  # never early
    assert wall.next(timeout=0.01) == []
    wall.close()


def test_can_frame_bits_and_bus_load_match_the_textbook() -> None:
    from forcerig.rig.metrics.analysis import bus_load
    from forcerig.rig.metrics.canfold import can_frame_bits

    assert can_frame_bits(8) == (111, 135)  # the classic 8-byte standard frame
    assert can_frame_bits(0) == (47, 55)
    assert can_frame_bits(8, extended=True)[0] == 131
    with pytest.raises(ValueError):
        can_frame_bits(9)
    # 2000 frames of 8 bytes in one second at 1 Mbit/s: 22.2% .. 27.0% of the bus
    frames = [{"recv_ns": int(i * 1e9 / 1999), "dlc": 8, "is_extended_id": False}
              for i in range(2000)]
    bl = bus_load(frames, 1e6)
    assert bl.load_min == pytest.approx(0.222) and bl.load_max == pytest.approx(0.270)
    assert bus_load(frames[:1], 1e6) is None
