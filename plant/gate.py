"""Which command the plant applies this step: the watchdog and the stale-command check.

Pure and clock-free: the plant's loop passes the step, the current monotonic time and the
newest command with its arrival time, and applies what comes back; tests pass times of
their own (an injected clock), so the watchdog is tested to the nanosecond, not against
this machine's speed.

- Watchdog (realtime): a command that arrived more than ``watchdog_s`` ago is not
  applied: the controller has fallen silent, the arm is held.
- Stale command (both clocks): a command computed from a state more than ``stale_s``
  older than the current step is not applied either (it answers a past the arm has left).
Either way the first step of a hold is reported once (``watchdog_trip`` or
``stale_command``), and counted in ``watchdog_trips``; every stale command is counted in
``commands_stale``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar


class _Stepped(Protocol):
    @property
    def step(self) -> int: ...


C = TypeVar("C", bound=_Stepped)


@dataclass(frozen=True)
class Gate(Generic[C]):
    """The plant's limits on the commands it applies."""

    dt: float  # plant step, s
    watchdog_s: float  # realtime: the longest silence before the arm is held, s
    stale_s: float  # the oldest state a command may answer, s

    def admit(self, k: int, now_ns: int | None, cmd: C | None, recv_ns: int, holding: bool,
              counters: Counter[str]) -> tuple[C | None, list[tuple[str, str]]]:
        """The command to apply at step ``k`` (None = hold the arm) and the events to report.

        ``now_ns`` is None under lockstep (no watchdog on wall time there); ``holding``
        says whether the arm was held at the previous step (events only on a change).
        """
        events: list[tuple[str, str]] = []
        if cmd is not None and now_ns is not None and now_ns - recv_ns > self.watchdog_s * 1e9:
            if not holding:
                counters["watchdog_trips"] += 1
                events.append(("watchdog_trip", f"no command for {self.watchdog_s:g} s"))
            cmd = None
        if cmd is not None and (k - cmd.step) * self.dt > self.stale_s:
            counters["commands_stale"] += 1
            if not holding:
                counters["watchdog_trips"] += 1
                events.append(("stale_command", f"the newest command answers state "
                               f"{cmd.step}, {k - cmd.step} steps old: holding the arm"))
            cmd = None
        return cmd, events
