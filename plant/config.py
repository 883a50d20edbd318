"""The plant's configuration: the arm's initial state and limits, the environment, the
disturbance (composed and validated by the scenario, ``rig/scenario.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from forcerig.bus.config import NodeSetup, Vec3, Vec6


@dataclass(frozen=True)
class PlantCfg:
    """The DART plant: initial state, actuator limits, watchdog."""

    q0: Vec6 = field(default_factory=lambda: [0.0, 0.6, 2.6, 0.0, 0.6, 0.0])  # rad
    dq0: Vec6 = field(default_factory=lambda: [0.0] * 6)  # rad/s
    tool_mass: float = 1.0  # kg, tool welded behind the F/T sensor
    absurd_factor: float = 10.0  # commands above this times the torque limit are refused
    watchdog: float = 0.05  # s without a fresh command (realtime) before the arm is held
    stale_command: float = 0.1  # s: a command computed from an older state is not applied
    lockstep_timeout: float = 5.0  # wall s a lockstep plant waits for a command
    # watchdog hold: joint damping added to gravity compensation, N m s/rad
    hold_damping: Vec6 = field(default_factory=lambda: [20.0, 20.0, 10.0, 0.5, 0.5, 0.2])
    force_limit: float = 400.0  # N: a contact force above this stops the run (unstable)
    speed_limit: float = 8.0  # rad/s: a joint faster than this stops the run (unstable)


@dataclass(frozen=True)
class EnvironmentCfg:
    """What the tool tip can touch."""

    kind: str = "free"  # free | wall | msd (mass-spring-damper surface)
    point: Vec3 = field(default_factory=lambda: [0.6, 0.0, 0.0])  # a point of the surface, world, m
    normal: Vec3 = field(default_factory=lambda: [-1.0, 0.0, 0.0])  # outward normal, to the arm
    m_e: float = 1.0  # msd: surface mass M_E, kg
    d_e: float = 50.0  # msd: surface damping D_E, N s/m
    k_e: float = 5000.0  # msd: surface stiffness K_E, N/m
    friction: float = 0.0  # Coulomb friction coefficient of the surface (0: normal force only)


@dataclass(frozen=True)
class DisturbanceCfg:
    """External force at a named point of the arm (the unmodeled f of Section III)."""

    kind: str = "none"  # none | constant | step | ramp | sinusoid | pulse
    point: str = "tip"  # named point: tip | elbow | wrist | flange
    force: Vec3 = field(default_factory=lambda: [0.0, 0.0, 0.0])  # N, world (sinusoid: amplitude)
    offset: Vec3 = field(default_factory=lambda: [0.0, 0.0, 0.0])  # N, world, added (sinusoid mean)
    t_on: float = 0.0  # s: step/ramp/pulse start
    t_off: float = math.inf  # s: pulse end
    ramp_time: float = 1.0  # s: ramp from 0 to force
    freq: float = 1.0  # Hz: sinusoid


class PlantSetup(NodeSetup, Protocol):
    """What the plant reads of a scenario."""

    @property
    def plant(self) -> PlantCfg: ...
    @property
    def environment(self) -> EnvironmentCfg: ...
    @property
    def disturbance(self) -> DisturbanceCfg: ...
