"""Injected clocks for the process loops.

No control law reads the wall clock: loops ask their clock. ``LockstepClock`` never
sleeps (simulation time advances by dt per step, as fast as the peers allow);
``WallClock`` paces steps to absolute deadlines computed from ``perf_counter_ns`` so
the period does not drift, and says by how much each deadline was missed. A step more
than SLIP_AFTER_STEPS periods late gives up the missed deadlines instead of running
them back to back, and counts a slip: simulated time then pauses for as long as the
process was held up, and the loop it closes runs on at its own rate.

Why so soon: steps run back to back are a burst the peers cannot follow. After a 3 s
SIGSTOP the plant ran 3000 steps in a burst and the arm went unstable; on a 2-core
virtual machine whose host takes its CPUs away for a few ms at a time (steal time,
4-37% in a realtime run, /proc/stat), a 100 ms threshold let every such stall turn into
a burst, the burst into a loaded machine and more stalls, and the loop delay the run
measures into the machine's (p99 of 30-70 samples in the bursts against 3-5 outside).
A slip is still an overrun (the step woke more than a period late), counted as such,
and the time given up is in ``slipped_ns``: a run's report says how its clock fared.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

SLIP_AFTER_STEPS: Final = 2  # periods late: the clock slips (a shorter delay is caught up)


@dataclass
class LockstepClock:
    """Simulation time only: ``wait_step`` returns at once."""

    dt: float
    step: int = 0
    realtime: bool = field(default=False, init=False)

    @property
    def t(self) -> float:
        """Simulation time of the current step, s."""
        return self.step * self.dt

    def start(self) -> None:
        """Begin counting steps (nothing to do without a wall clock)."""

    def wait_step(self) -> int:
        """Advance to the next step; returns 0 (never late)."""
        self.step += 1
        return 0


@dataclass
class WallClock:
    """Steps paced at 1/dt on the wall clock, to absolute deadlines."""

    dt: float
    step: int = 0
    now_ns: Callable[[], int] = time.perf_counter_ns  # injected in tests
    sleep: Callable[[float], None] = time.sleep
    slip_after: float | None = None  # s late that slips the clock; None: SLIP_AFTER_STEPS dt
    realtime: bool = field(default=True, init=False)
    _t0_ns: int = field(default=0, init=False)
    overruns: int = field(default=0, init=False)
    slips: int = field(default=0, init=False)  # times the deadlines were given up
    slipped_ns: int = field(default=0, init=False)  # wall time given up, in all

    @property
    def t(self) -> float:
        """Simulation time of the current step, s."""
        return self.step * self.dt

    def start(self) -> None:
        """Fix the time origin: step k is due at t0 + k*dt."""
        self._t0_ns = self.now_ns()

    def until_next_ns(self) -> int:
        """ns from now to the next step's deadline (0 if it has passed)."""
        return max(0, self._t0_ns + round((self.step + 1) * self.dt * 1e9) - self.now_ns())

    def wait_step(self) -> int:
        """Sleep until the next step's deadline; returns how late we woke, ns.

        Sleeps to the absolute deadline (no spinning: on a 2-core machine a spin steals
        the peers' CPU); with a 1 us timer slack (``bus.timing.sched.best``) the wake-up comes
        ~50-100 us after the deadline. A step overruns when it wakes more than dt late;
        one more than ``slip_after`` late slips the clock: the next step is due dt after
        this one (counted in ``slips``, the time given up in ``slipped_ns``).
        """
        self.step += 1
        deadline = self._t0_ns + round(self.step * self.dt * 1e9)
        now = self.now_ns()
        if deadline > now:
            self.sleep((deadline - now) / 1e9)
            now = self.now_ns()
        late = now - deadline
        if late > self.dt * 1e9:
            self.overruns += 1
        slip_after = SLIP_AFTER_STEPS * self.dt if self.slip_after is None else self.slip_after
        if late > slip_after * 1e9:
            self._t0_ns += late
            self.slips += 1
            self.slipped_ns += late
        return late


def steps_per(rate_hz: float, dt: float) -> int:
    """Plant steps per period of something at ``rate_hz`` (the sensor's samples, the view's
    frames): the one rounding of 1 / (rate dt) every node and the recorder use."""
    return max(1, round(1.0 / (rate_hz * dt)))


def make_clock(kind: str, dt: float) -> LockstepClock | WallClock:
    """The clock named by a scenario: ``lockstep`` or ``realtime``."""
    if kind == "lockstep":
        return LockstepClock(dt)
    if kind == "realtime":
        return WallClock(dt)
    from forcerig.errors import ConfigError

    raise ConfigError(f"bad clock {kind!r}; allowed: lockstep, realtime", key="clock")
