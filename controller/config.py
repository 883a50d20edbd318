"""The controller's configuration: the law and its gains.

A typed section (``bus.config.Config``) that the scenario (``rig/scenario.py``) composes
and validates on load.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Protocol

import msgspec

from forcerig.bus.config import (
    NONNEGATIVE,
    POSITIVE,
    Config,
    Gains3,
    Gains6,
    GainsN,
    NodeSetup,
    Vec3,
    Vec6,
    VecN,
    vec,
    zeros,
)

#: the paper's laws, by the names the law book gives them (controller.lawbook.paper); a
#: scenario may also name a law of its own package (controller.lawbook)
PAPER_LAWS = ("joint_pd", "task_pd", "hybrid", "impedance", "compensated",
              "force_impedance", "force_direct", "force_integral")
SampleWindow = Annotated[list[Annotated[int, NONNEGATIVE]],
                         msgspec.Meta(min_length=2, max_length=2)]


class ControllerCfg(Config, frozen=True):
    """The control law and its gains."""

    # joint_pd (3.3a) | task_pd (3.3b) | hybrid (3.10) | impedance (4.1) | compensated (4.2)
    # | force_impedance (5.13) | force_direct (5.20) | force_integral (5.22); or a law of
    # your own: "pkg.module:Class", or the name its package gives it (entry point group
    # forcerig.laws). Checked on load, with params, by the law book (controller.lawbook)
    law: str = "joint_pd"
    # the parameters of a law of your own (its Config); the paper's laws take none (their
    # gains are the keys of this section)
    params: dict[str, Any] = msgspec.field(default_factory=dict)
    # set point, rad, one per joint: theta_d of (3.3a)
    q_d: VecN = vec(0.0, 0.6, 2.6, 0.0, 0.6, 0.0)
    kp: GainsN = vec(400.0, 400.0, 200.0, 20.0, 20.0, 10.0)  # N m/rad, K_p of (3.3a), per joint
    kv: GainsN = vec(40.0, 40.0, 15.0, 0.6, 0.5, 0.15)  # N m s/rad, K_v of (3.3a), per joint
    # task-space gains of (3.3b) [rotation x3; translation x3]: [N m/rad; N/m] and
    # [N m s/rad; N s/m]
    kp_task: Gains6 = vec(80.0, 80.0, 80.0, 3000.0, 3000.0, 3000.0)
    kv_task: Gains6 = vec(0.4, 0.4, 0.4, 200.0, 200.0, 200.0)
    kp_scale: Annotated[float, POSITIVE] = 1.0  # multiplies kp / kp_task (III-3 uses x1, x2, x4)
    # N m s/rad: an arm of more than six joints damps its self-motion (the null space of
    # the tip's Jacobian) under the task-space laws with this gain (not the paper's: its
    # arm has six; no effect on one of six or fewer)
    kv_null: Annotated[float, NONNEGATIVE] = 2.0
    point: str = "elbow"  # hybrid: the point of disturbance (a named point of the arm)
    kp1: Gains3 = vec(0.0, 0.0, 0.0)  # hybrid (3.10): N/m at the point
    kv1: Gains3 = vec(0.0, 0.0, 0.0)  # hybrid (3.10): N s/m at the point
    # F/T reading older than this many samples is stale
    stale_samples: Annotated[int, NONNEGATIVE] = 5
    ft_tare: bool = True  # tare the F/T reading at start (at rest) and remove the tool weight
    # samples averaged: [first, last)
    ft_tare_window: SampleWindow = msgspec.field(default_factory=lambda: [20, 120])
    # Section IV: impedance (4.1) at frame b, diagonal [rot x3; lin x3]
    m_des: Gains6 = zeros(6)  # M_des, [kg m^2; kg]
    d_des: Gains6 = vec(5.0, 5.0, 5.0, 200.0, 200.0, 200.0)  # D_des of (4.1), N s/m
    k_des: Gains6 = vec(50.0, 50.0, 50.0, 1000.0, 1000.0, 1000.0)  # K_des of (4.1)
    f_des_b: Vec6 = zeros(6)  # desired wrench at b of (4.1) [N m; N]
    r_tb: Vec3 = vec(0.0, 0.0, 0.0)  # tip -> b, tool frame, m
    # (4.2) force compensation: none | exact | approx (f_appr = comp_scale f + comp_bias)
    compensation: Literal["none", "exact", "approx"] = "none"
    comp_scale: Annotated[float, NONNEGATIVE] = 1.0  # approx: scale of the measured force
    comp_bias: Vec6 = zeros(6)  # approx: added wrench [N m; N]
    # Section V: force along n = -environment.normal, position in the complement
    # N the arm should exert on the surface: f_E_des of (5.13), (5.20), (5.22)
    f_des: Annotated[float, NONNEGATIVE] = 10.0
    d_des_n: Annotated[float, NONNEGATIVE] = 1000.0  # (5.13) N s/m
    kp_n: Annotated[float, NONNEGATIVE] = 3000.0  # (5.13) N/m along n
    kv_n: Annotated[float, NONNEGATIVE] = 100.0  # (5.13) N s/m along n
    k_f: Annotated[float, NONNEGATIVE] = 0.5  # (5.20) unitless, (5.22) 1/s
    # (5.20)/(5.22): m/s of the position approach to contact
    approach_speed: Annotated[float, NONNEGATIVE] = 0.02
    switch_force: Annotated[float, NONNEGATIVE] = 0.0  # N along n that ends the approach (0: f_des)


class _SensorRate(Protocol):
    @property
    def rate_hz(self) -> float: ...


class _ToolAndTimeout(Protocol):
    @property
    def arm(self) -> str: ...
    @property
    def urdf(self) -> str: ...
    @property
    def base(self) -> str: ...
    @property
    def flange(self) -> str: ...
    @property
    def tool_mass(self) -> float: ...
    @property
    def tool_length(self) -> float: ...
    @property
    def lockstep_timeout(self) -> float: ...


class _Surface(Protocol):
    @property
    def normal(self) -> Vec3: ...


class ControllerSetup(NodeSetup, Protocol):
    """What the controller reads of a scenario: its own section, and of the others only
    what it is told as a model -- the arm (its URDF), the sensor's rate, the tool's mass,
    the surface's normal
    -- and the lockstep timeout (typed by shape here, so that it imports no other node)."""

    @property
    def controller(self) -> ControllerCfg: ...
    @property
    def sensor(self) -> _SensorRate: ...
    @property
    def plant(self) -> _ToolAndTimeout: ...
    @property
    def environment(self) -> _Surface: ...
