"""The realtime clock, on an injected time: pacing, overruns, and the slip after a stall."""

from __future__ import annotations

from forcerig.bus.timing.clock import WallClock

MS = 1_000_000


class FakeTime:
    """perf_counter_ns and sleep of a machine where only the test moves time on."""

    def __init__(self) -> None:
        self.ns = 0

    def now(self) -> int:
        return self.ns

    def sleep(self, s: float) -> None:
        self.ns += round(s * 1e9) + 50_000  # every wake-up 50 us late


def test_steps_are_paced_to_absolute_deadlines() -> None:
    ft = FakeTime()
    c = WallClock(0.001, now_ns=ft.now, sleep=ft.sleep)
    c.start()
    lates = [c.wait_step() for _ in range(100)]
    assert all(la == 50_000 for la in lates)  # no drift: each deadline is t0 + k dt
    assert ft.ns == 100 * MS + 50_000 and c.overruns == 0 and c.slips == 0


def test_a_short_stall_is_caught_up_a_longer_one_slips() -> None:
    ft = FakeTime()
    c = WallClock(0.001, now_ns=ft.now, sleep=ft.sleep)
    c.start()
    c.wait_step()
    ft.ns += int(2.5 * MS)  # 2.5 ms of jitter: woke 1.55 ms late, within SLIP_AFTER_STEPS
    assert c.wait_step() > MS and c.overruns == 1 and c.slips == 0
    assert c.wait_step() < MS  # the next one is on time again: no sleep was needed
    for _ in range(30):
        c.wait_step()
    assert c.slips == 0 and c.overruns == 1
    ft.ns += 20 * MS  # held up for 20 ms (a stolen CPU, a stop): no burst of 20 steps
    assert c.wait_step() > 19 * MS
    assert c.slips == 1 and c.overruns == 2 and c.slipped_ns > 19 * MS
    # the missed deadlines are given up: the next step is due dt after the late one
    before = ft.ns
    assert c.wait_step() == 50_000
    assert ft.ns - before == MS + 50_000
    assert c.overruns == 2
    ft.ns += 3000 * MS  # stopped for 3 s
    assert c.wait_step() > 2900 * MS
    assert c.slips == 2 and c.slipped_ns > 3018 * MS and c.overruns == 3


def test_the_slip_threshold_can_be_set() -> None:
    ft = FakeTime()
    c = WallClock(0.001, now_ns=ft.now, sleep=ft.sleep, slip_after=0.1)
    c.start()
    c.wait_step()
    ft.ns += 20 * MS  # under 100 ms: caught up, step by step, late at each
    for _ in range(20):
        c.wait_step()
    assert c.slips == 0 and c.overruns >= 15
