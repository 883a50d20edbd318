"""Which command the plant applies this step: the watchdog and the stale-command check.

Pure and clock-free: the plant's loop passes the step, the current monotonic time and the
newest command with its arrival time, and applies what comes back; tests pass times of
their own (an injected clock), so the watchdog is tested to the nanosecond, not against
this machine's speed.

- Watchdog (realtime): a command that arrived more than ``watchdog_s`` ago is not
  applied: the controller has fallen silent, the arm is held.
- Stale command (both clocks): a command computed from a state more than ``stale_s``
  older than the current step is not applied either (it answers a past the arm has left).
Either way the hold is reported once when it starts or when its reason changes
(``watchdog_trip`` or ``stale_command``: a silence that turns into stale answers is both,
in that order), and counted in ``watchdog_trips``; every stale command is counted in
``commands_stale``. The caller passes the reason of the previous step's hold (``HOLD_*``,
or ``RUN`` when a command was applied), so the gate itself keeps no state.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar


class _Stepped(Protocol):
    @property
    def step(self) -> int: ...


C = TypeVar("C", bound=_Stepped)

RUN = ""  # a command was applied
HOLD_NONE = "none"  # no command yet, or the plant refused the one it had
HOLD_WATCHDOG = "watchdog"  # the controller fell silent
HOLD_STALE = "stale"  # the newest command answers a state too old


@dataclass(frozen=True)
class Gate(Generic[C]):
    """The plant's limits on the commands it applies."""

    dt: float  # plant step, s
    watchdog_s: float  # realtime: the longest silence before the arm is held, s
    stale_s: float  # the oldest state a command may answer, s

    def admit(self, k: int, now_ns: int | None, cmd: C | None, recv_ns: int, previous: str,
              counters: Counter[str]) -> tuple[C | None, str, list[tuple[str, str]]]:
        """The command to apply at step ``k`` (None = hold the arm), why not, and the events.

        ``now_ns`` is None under lockstep (no watchdog on wall time there); ``previous`` is
        the reason returned for the previous step (events only when it changes).
        """
        events: list[tuple[str, str]] = []
        if cmd is None:
            return None, HOLD_NONE, events
        if now_ns is not None and now_ns - recv_ns > self.watchdog_s * 1e9:
            if previous != HOLD_WATCHDOG:
                counters["watchdog_trips"] += 1
                events.append(("watchdog_trip", f"no command for {self.watchdog_s:g} s"))
            return None, HOLD_WATCHDOG, events
        if (k - cmd.step) * self.dt > self.stale_s:
            counters["commands_stale"] += 1
            if previous != HOLD_STALE:
                counters["watchdog_trips"] += 1
                events.append(("stale_command", f"the newest command answers state "
                               f"{cmd.step}, {k - cmd.step} steps old: holding the arm"))
            return None, HOLD_STALE, events
        return cmd, RUN, events
