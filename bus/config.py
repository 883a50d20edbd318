"""The run's and the links' configuration: the clock, the step, the seed, the impairments.

The scenario (``rig/scenario.py``) composes these with the plant's, the sensor's and the
controller's own (``plant/config.py``, ``sensor/config.py``, ``controller/config.py``)
and validates them on load; every node reads the run and its links from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol

from forcerig.bus.impair import LINKS, LinkImpairment, impairments_from_table

# -- the constraints a config field carries on its annotation ----------------------------
# ``Annotated[float, POSITIVE]``: the scenario's loader (``rig/scenario.py``) reads them and
# refuses a value outside them, naming the file, the key and what is allowed.


@dataclass(frozen=True)
class Size:
    """A vector of exactly ``n`` numbers."""

    n: int


@dataclass(frozen=True)
class OneOf:
    """One of the given strings."""

    choices: tuple[str, ...]


@dataclass(frozen=True)
class Bound:
    """A number (or every number of a vector) above ``lo`` (``> lo`` if strict, else
    ``>=``) and, if ``hi`` is set, at most ``hi``; ``what`` names the numbers in the
    message ("gains must be >= 0")."""

    lo: float
    strict: bool
    hi: float | None = None
    what: str = ""

    def holds(self, v: float) -> bool:
        """Whether ``v`` is within the bound."""
        above = v > self.lo if self.strict else v >= self.lo
        return above and (self.hi is None or v <= self.hi)

    def message(self, v: object) -> str:
        """The error for a value outside the bound."""
        if self.hi is not None:
            return f"a fraction of the run in ({self.lo:g}, {self.hi:g}], got {v!r}"
        rel = ">" if self.strict else ">="
        return f"{self.what + ' ' if self.what else ''}must be {rel} {self.lo:g}, got {v!r}"


class MayBeInfinite:
    """A number that may be ``inf`` (every other number of a config must be finite)."""


POSITIVE = Bound(0.0, strict=True)
NONNEGATIVE = Bound(0.0, strict=False)
GAINS = Bound(0.0, strict=False, what="gains")  # every element of a vector of gains >= 0
FRACTION = Bound(0.0, strict=True, hi=1.0)

Vec3 = Annotated[list[float], Size(3)]
Vec6 = Annotated[list[float], Size(6)]
Gains3 = Annotated[Vec3, GAINS]  # three gains, each >= 0
Gains6 = Annotated[Vec6, GAINS]  # six gains, each >= 0

@dataclass(frozen=True)
class RunCfg:
    """What the experiment is and how long it runs."""

    id: str = "custom"  # row of the claims table, e.g. "III-1"
    title: str = ""  # one line for humans
    claim: str = ""  # the paper's claim this scenario tests
    duration: Annotated[float, POSITIVE] = 3.0  # simulated seconds
    seed: int = 1  # seeds every random source of the run (sensor noise, ...)
    # lockstep (deterministic) | realtime (plant paced on the wall clock)
    clock: Annotated[str, OneOf(('lockstep', 'realtime'))] = "lockstep"
    dt: Annotated[float, POSITIVE] = 0.001  # plant step, s (1 kHz)
    # fraction of the run at its end used for steady-state values
    settle: Annotated[float, FRACTION] = 0.25
    # realtime clock: SCHED_FIFO priority asked for the nodes (0 = none)
    rt_priority: Annotated[int, NONNEGATIVE] = 50


@dataclass(frozen=True)
class LinkCfg:
    """The links between processes: the lockstep structure, the CAN bus, the impairments.

    ``state``, ``truth``, ``can`` and ``command`` are the network impairments of the four
    links (:mod:`bus.impair`): tables such as ``[link.command] delay = "2ms"``, validated
    by :func:`bus.impair.impairments_from_table`; empty = a perfect link.
    """

    # lockstep: the command of state k is applied at step k + delay
    command_delay: Annotated[int, NONNEGATIVE] = 1
    # lockstep: the controller at state k uses the F/T sample of k - ft_delay
    ft_delay: Annotated[int, NONNEGATIVE] = 0
    can_bus: str = "auto"  # auto | socketcan:IFACE | loopback:HOST:PORT | virtual:NAME
    # bit/s of the CAN bus, for the bus load analyse reports
    can_bitrate: Annotated[float, POSITIVE] = 1e6
    state: dict[str, Any] = field(default_factory=dict)  # plant -> controller joint state
    truth: dict[str, Any] = field(default_factory=dict)  # plant -> sensor true wrench
    can: dict[str, Any] = field(default_factory=dict)  # sensor -> controller CAN frames
    command: dict[str, Any] = field(default_factory=dict)  # controller -> plant torque

    def impairments(self) -> dict[str, LinkImpairment]:
        """The validated impairment of every link, by name (:data:`bus.impair.LINKS`)."""
        return impairments_from_table({n: getattr(self, n) for n in LINKS})


class NodeSetup(Protocol):
    """What every node reads of a scenario: the run, the links, the number of steps.

    The scenario (``rig/scenario.py``) satisfies it; a node types its argument with its
    own extension of it, so that no node imports the rig above it.
    """

    @property
    def run(self) -> RunCfg: ...
    @property
    def link(self) -> LinkCfg: ...
    @property
    def n_steps(self) -> int: ...
