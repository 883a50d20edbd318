"""The run's and the links' configuration: the clock, the step, the seed, the impairments.

The scenario (``rig/scenario.py``) composes these with the plant's, the sensor's and the
controller's own (``plant/config.py``, ``sensor/config.py``, ``controller/config.py``)
and validates them on load; every node reads the run and its links from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from forcerig.bus.impair import LINKS, LinkImpairment, impairments_from_table

Vec3 = list[float]
Vec6 = list[float]

@dataclass(frozen=True)
class RunCfg:
    """What the experiment is and how long it runs."""

    id: str = "custom"  # row of the claims table, e.g. "III-1"
    title: str = ""  # one line for humans
    claim: str = ""  # the paper's claim this scenario tests
    duration: float = 3.0  # simulated seconds
    seed: int = 1  # seeds every random source of the run (sensor noise, ...)
    clock: str = "lockstep"  # lockstep (deterministic) | realtime (plant paced on the wall clock)
    dt: float = 0.001  # plant step, s (1 kHz)
    settle: float = 0.25  # fraction of the run at its end used for steady-state values
    rt_priority: int = 50  # realtime clock: SCHED_FIFO priority asked for the nodes (0 = none)


@dataclass(frozen=True)
class LinkCfg:
    """The links between processes: the lockstep structure, the CAN bus, the impairments.

    ``state``, ``truth``, ``can`` and ``command`` are the network impairments of the four
    links (:mod:`bus.impair`): tables such as ``[link.command] delay = "2ms"``, validated
    by :func:`bus.impair.impairments_from_table`; empty = a perfect link.
    """

    command_delay: int = 1  # lockstep: the command of state k is applied at step k + delay
    ft_delay: int = 0  # lockstep: the controller at state k uses the F/T sample of k - ft_delay
    can_bus: str = "auto"  # auto | socketcan:IFACE | loopback:HOST:PORT | virtual:NAME
    can_bitrate: float = 1e6  # bit/s of the CAN bus, for the bus load analyse reports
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
