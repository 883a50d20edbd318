"""The plant's watchdog and stale-command check, with an injected clock (no wall time)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from forcerig.plant.gate import HOLD_NONE, HOLD_STALE, RUN, Gate

MS = 1_000_000  # ns


@dataclass(frozen=True)
class Cmd:
    step: int


GATE: Gate[Cmd] = Gate(dt=0.001, watchdog_s=0.05, stale_s=0.1)


def run(arrivals: dict[int, int], steps: int) -> tuple[list[bool], list[tuple[int, str]], Counter]:
    """Steps 0..steps-1 at 1 ms each; a command answering step j-1 arrives at step j when
    ``arrivals`` says so (j -> its arrival time in ms); returns (applied?, events, counters)."""
    counters: Counter[str] = Counter()
    newest: tuple[Cmd, int] | None = None
    held_for, applied, events = HOLD_NONE, [], []
    for k in range(steps):
        now = k * MS
        if k in arrivals:
            newest = (Cmd(k - 1), arrivals[k] * MS)
        cmd, held_for, ev = GATE.admit(k, now, *(newest or (None, 0)), held_for, counters)
        events += [(k, kind) for kind, _ in ev]
        applied.append(cmd is not None)
    return applied, events, counters


def test_commands_that_keep_coming_are_applied_and_nothing_is_reported() -> None:
    applied, events, counters = run({k: k for k in range(1, 300)}, 300)
    assert all(applied[1:])
    assert events == [] and counters["watchdog_trips"] == 0


def test_watchdog_trips_exactly_when_the_silence_exceeds_its_limit() -> None:
    # the last command arrives at step 100; 50 ms later it is still good, 51 ms later not
    applied, events, counters = run({k: k for k in range(1, 101)}, 300)
    assert applied[150] and not applied[151]
    assert events == [(151, "watchdog_trip")]  # reported once, not every held step
    assert counters["watchdog_trips"] == 1
    assert not any(applied[151:])


def test_watchdog_clears_when_commands_come_back_and_trips_again() -> None:
    arrivals = {k: k for k in [*range(1, 101), *range(200, 300)]}
    applied, events, counters = run(arrivals, 400)
    assert all(applied[200:350]) and not applied[350]  # 299 + 51 ms
    assert [kind for _, kind in events] == ["watchdog_trip", "watchdog_trip"]
    assert counters["watchdog_trips"] == 2


def test_a_command_computed_from_an_old_state_is_stale_and_not_applied() -> None:
    counters: Counter[str] = Counter()
    ok, why, ev = GATE.admit(1000, 1000 * MS, Cmd(900), 1000 * MS, RUN, counters)
    assert ok is not None and why == RUN and ev == []  # 100 ms old: at the limit, applied
    cmd, why, ev = GATE.admit(1000, 1000 * MS, Cmd(899), 1000 * MS, RUN, counters)
    assert cmd is None and why == HOLD_STALE and [kind for kind, _ in ev] == ["stale_command"]
    assert counters["commands_stale"] == 1 and counters["watchdog_trips"] == 1
    cmd, why, ev = GATE.admit(1001, 1001 * MS, Cmd(899), 1001 * MS, why, counters)
    assert cmd is None and ev == []  # already holding for it: counted, not reported again
    assert counters["commands_stale"] == 2 and counters["watchdog_trips"] == 1


def test_a_silence_that_turns_into_stale_answers_reports_both() -> None:
    # a lagging controller: silent for 60 ms (watchdog), then answers to states 150 ms old
    counters: Counter[str] = Counter()
    why, kinds = HOLD_NONE, []
    for k, cmd, recv_ms in [(100, Cmd(99), 100), (161, Cmd(99), 100), (162, Cmd(12), 162),
                            (163, Cmd(13), 163)]:
        _, why, ev = GATE.admit(k, k * MS, cmd, recv_ms * MS, why, counters)
        kinds += [kind for kind, _ in ev]
    assert kinds == ["watchdog_trip", "stale_command"]
    assert why == HOLD_STALE and counters["commands_stale"] == 2


def test_a_first_command_that_is_already_stale_is_reported() -> None:
    # the arm is held from the start; the controller's very first answer is too old
    counters: Counter[str] = Counter()
    _, why, _ = GATE.admit(0, 0, None, 0, HOLD_NONE, counters)
    assert why == HOLD_NONE
    _, why, ev = GATE.admit(300, 300 * MS, Cmd(5), 300 * MS, why, counters)
    assert why == HOLD_STALE and [kind for kind, _ in ev] == ["stale_command"]
    _, why, ev = GATE.admit(301, 301 * MS, None, 0, why, counters)
    assert why == HOLD_NONE and ev == []


def test_no_watchdog_on_wall_time_under_lockstep() -> None:
    counters: Counter[str] = Counter()
    cmd, why, ev = GATE.admit(10, None, Cmd(9), 0, RUN, counters)
    assert cmd == Cmd(9) and why == RUN and ev == []
