"""The receiving ends of impaired links: when messages become usable, and what is dropped."""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest

from forcerig.bus.impair import Impairer, LinkImpairment
from forcerig.bus.linkrx import Freshness, StepLink, WallLink, make_impairer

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


def test_wall_link_without_impairment_delivers_at_once_on_the_caller_thread() -> None:
    got = []
    link: WallLink[str] = WallLink("command", None, lambda m, r: got.append(
        (m, r, threading.current_thread().name)), Counter())
    link.offer(0, "a", 123)
    assert got == [("a", 123, threading.current_thread().name)]
    link.close()


def test_wall_link_delays_in_wall_time_and_stamps_the_release() -> None:
    got: list[tuple[int, int]] = []
    c: Counter[str] = Counter()
    link: WallLink[int] = WallLink("command", Impairer(LinkImpairment(delay=0.03), 0,
                                                       "command"), lambda m, r: got.append(
                                                           (m, r)), c)
    t0 = time.monotonic_ns()
    link.offer(1, 7, t0)
    time.sleep(0.01)
    assert got == []
    deadline = time.monotonic() + 2
    while not got and time.monotonic() < deadline:
        time.sleep(0.005)
    assert got and got[0][0] == 7
    assert got[0][1] - t0 >= 30e6  # released no earlier than its delay
    link.offer(2, 8, time.monotonic_ns())
    link.close()  # still in flight: dropped and counted
    assert c["command_in_flight_at_end"] == 1


def test_wall_link_loss_is_counted() -> None:
    c: Counter[str] = Counter()
    link: WallLink[int] = WallLink("can", Impairer(LinkImpairment(loss=1.0), 0, "can"),
                                   lambda m, r: pytest.fail("delivered"), c)
    for i in range(10):
        link.offer(i, i, 0)
    link.close()
    assert c["can_lost"] == 10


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
