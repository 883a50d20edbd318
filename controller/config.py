"""The controller's configuration: the law and its gains (composed and validated by the
scenario, ``rig/scenario.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Protocol

from forcerig.bus.config import NONNEGATIVE, POSITIVE, Gains3, Gains6, NodeSetup, OneOf, Vec3, Vec6
from forcerig.robot import POINT_NAMES

LAWS = OneOf(("joint_pd", "task_pd", "hybrid", "impedance", "compensated",
              "force_impedance", "force_direct", "force_integral"))
POINTS = OneOf(POINT_NAMES)  # the named points of the arm (forcerig/robot.py)


@dataclass(frozen=True)
class ControllerCfg:
    """The control law and its gains."""

    # joint_pd (3.3a) | task_pd (3.3b) | hybrid (3.10) | impedance (4.1) | compensated (4.2)
    # | force_impedance (5.13) | force_direct (5.20) | force_integral (5.22)
    law: Annotated[str, LAWS] = "joint_pd"
    q_d: Vec6 = field(default_factory=lambda: [0.0, 0.6, 2.6, 0.0, 0.6, 0.0])  # set point, rad
    kp: Gains6 = field(default_factory=lambda: [400.0, 400.0, 200.0, 20.0, 20.0, 10.0])  # N m/rad
    kv: Gains6 = field(default_factory=lambda: [40.0, 40.0, 15.0, 0.6, 0.5, 0.15])  # N m s/rad
    # task-space gains [rotation x3; translation x3]: [N m/rad; N/m] and [N m s/rad; N s/m]
    kp_task: Gains6 = field(default_factory=lambda: [80.0, 80.0, 80.0, 3000.0, 3000.0, 3000.0])
    kv_task: Gains6 = field(default_factory=lambda: [0.4, 0.4, 0.4, 200.0, 200.0, 200.0])
    kp_scale: Annotated[float, POSITIVE] = 1.0  # multiplies kp / kp_task (III-3 uses x1, x2, x4)
    point: Annotated[str, POINTS] = "elbow"  # hybrid: the point of disturbance
    kp1: Gains3 = field(default_factory=lambda: [0.0, 0.0, 0.0])  # hybrid: N/m at the point
    kv1: Gains3 = field(default_factory=lambda: [0.0, 0.0, 0.0])  # hybrid: N s/m at the point
    # F/T reading older than this many samples is stale
    stale_samples: Annotated[int, NONNEGATIVE] = 5
    ft_tare: bool = True  # tare the F/T reading at start (at rest) and remove the tool weight
    ft_tare_window: list[int] = field(default_factory=lambda: [20, 120])  # samples averaged
    # Section IV: impedance (4.1) at frame b, diagonal [rot x3; lin x3]
    m_des: Gains6 = field(default_factory=lambda: [0.0] * 6)  # [kg m^2; kg]
    d_des: Gains6 = field(default_factory=lambda: [5.0, 5.0, 5.0, 200.0, 200.0, 200.0])  # N s/m
    k_des: Gains6 = field(default_factory=lambda: [50.0, 50.0, 50.0, 1000.0, 1000.0, 1000.0])
    f_des_b: Vec6 = field(default_factory=lambda: [0.0] * 6)  # desired wrench at b [N m; N]
    r_tb: Vec3 = field(default_factory=lambda: [0.0, 0.0, 0.0])  # tip -> b, tool frame, m
    # (4.2) force compensation: none | exact | approx (f_appr = comp_scale f + comp_bias)
    compensation: Annotated[str, OneOf(('none', 'exact', 'approx'))] = "none"
    comp_scale: Annotated[float, NONNEGATIVE] = 1.0  # approx: scale of the measured force
    comp_bias: Vec6 = field(default_factory=lambda: [0.0] * 6)  # approx: added wrench [N m; N]
    # Section V: force along n = -environment.normal, position in the complement
    f_des: Annotated[float, NONNEGATIVE] = 10.0  # N the arm should exert on the surface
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
    def tool_mass(self) -> float: ...
    @property
    def lockstep_timeout(self) -> float: ...


class _Surface(Protocol):
    @property
    def normal(self) -> Vec3: ...


class ControllerSetup(NodeSetup, Protocol):
    """What the controller reads of a scenario: its own section, and of the others only
    what it is told as a model -- the sensor's rate, the tool's mass, the surface's normal
    -- and the lockstep timeout (typed by shape here, so that it imports no other node)."""

    @property
    def controller(self) -> ControllerCfg: ...
    @property
    def sensor(self) -> _SensorRate: ...
    @property
    def plant(self) -> _ToolAndTimeout: ...
    @property
    def environment(self) -> _Surface: ...
