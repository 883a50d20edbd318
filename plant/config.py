"""The plant's configuration: the arm's start and limits, the environment, the disturbance.

Typed sections (``bus.config.Config``) that the scenario (``rig/scenario.py``) composes
and validates on load.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Protocol

from forcerig.bus.config import (
    NONNEGATIVE,
    POSITIVE,
    Config,
    GainsN,
    MayBeInfinite,
    NodeSetup,
    Vec3,
    VecN,
    vec,
    zeros,
)


class PlantCfg(Config, frozen=True):
    """The DART plant: the arm, its initial state, actuator limits, watchdog."""

    # the arm: puma560 (the paper's, 6 joints) | panda (Franka Emika Panda, 7 joints); the
    # per-joint keys (plant.q0, plant.dq0, plant.hold_damping, controller.q_d, .kp, .kv)
    # have one value per joint, and their defaults are the PUMA's
    arm: str = "puma560"
    # a URDF of your own instead (a path, relative to the scenario's folder, or
    # package:resource): a serial chain of revolute joints (docs/your-own-arm.md)
    urdf: str = ""
    base: str = ""  # the chain's fixed base link ("": the arm's; for a urdf, its root link)
    flange: str = ""  # the link the F/T sensor is mounted on ("": the arm's; needed with urdf)
    q0: VecN = vec(0.0, 0.6, 2.6, 0.0, 0.6, 0.0)  # rad, one per joint
    dq0: VecN = zeros(6)  # rad/s, one per joint
    tool_mass: Annotated[float, NONNEGATIVE] = 1.0  # kg, tool welded behind the F/T sensor
    # m: the tool, a cylinder along the flange's z, from the sensor to its tip
    tool_length: Annotated[float, POSITIVE] = 0.12
    # commands above this times the torque limit are refused
    absurd_factor: Annotated[float, POSITIVE] = 10.0
    # s without a fresh command (realtime) before the arm is held
    watchdog: Annotated[float, POSITIVE] = 0.05
    # s: a command computed from an older state is not applied
    stale_command: Annotated[float, POSITIVE] = 0.1
    # wall s a lockstep plant waits for a command
    lockstep_timeout: Annotated[float, POSITIVE] = 5.0
    # watchdog hold: joint damping added to gravity compensation, N m s/rad
    hold_damping: GainsN = vec(20.0, 20.0, 10.0, 0.5, 0.5, 0.2)
    # N: a contact force above this stops the run (unstable)
    force_limit: Annotated[float, POSITIVE] = 400.0
    # rad/s: a joint faster than this stops the run (unstable)
    speed_limit: Annotated[float, POSITIVE] = 8.0


class EnvironmentCfg(Config, frozen=True):
    """What the tool tip can touch."""

    # free | wall | msd (mass-spring-damper surface)
    kind: Literal["free", "wall", "msd"] = "free"
    point: Vec3 = vec(0.6, 0.0, 0.0)  # a point of the surface, world, m
    normal: Vec3 = vec(-1.0, 0.0, 0.0)  # outward normal, to the arm
    m_e: Annotated[float, POSITIVE] = 1.0  # msd: surface mass M_E, kg (5.9)
    d_e: Annotated[float, NONNEGATIVE] = 50.0  # msd: surface damping D_E, N s/m (5.9)
    k_e: Annotated[float, NONNEGATIVE] = 5000.0  # msd: surface stiffness K_E, N/m (5.9)
    # Coulomb friction coefficient of the surface (0: normal force only)
    friction: Annotated[float, NONNEGATIVE] = 0.0


class DisturbanceCfg(Config, frozen=True):
    """External force at a named point of the arm (the unmodeled f of Section III)."""

    # none | constant | step | ramp | sinusoid | pulse
    kind: Literal["none", "constant", "step", "ramp", "sinusoid", "pulse"] = "none"
    # a named point of the arm: tip | flange | a moving link's name | the PUMA's elbow, wrist
    point: str = "tip"
    force: Vec3 = vec(0.0, 0.0, 0.0)  # N, world (sinusoid: amplitude)
    offset: Vec3 = vec(0.0, 0.0, 0.0)  # N, world, added (sinusoid mean)
    t_on: Annotated[float, NONNEGATIVE] = 0.0  # s: step/ramp/pulse start
    t_off: Annotated[float, MayBeInfinite()] = math.inf  # s: pulse end
    ramp_time: Annotated[float, POSITIVE] = 1.0  # s: ramp from 0 to force
    freq: Annotated[float, POSITIVE] = 1.0  # Hz: sinusoid


class PlantSetup(NodeSetup, Protocol):
    """What the plant reads of a scenario."""

    @property
    def plant(self) -> PlantCfg: ...
    @property
    def environment(self) -> EnvironmentCfg: ...
    @property
    def disturbance(self) -> DisturbanceCfg: ...
