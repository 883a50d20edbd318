"""The laws of Sections IV and V of Wen & Murphy (1991) as pure functions.

Section IV: the desired-impedance trajectory generator (4.1) feeding a stable
tracking law (the task PD of (3.3b)), and force compensation (4.2). Section V:
force control along the surface normal n with position control in its complement
(the selection of (5.6)-(5.7) with E spanning the complement of n): impedance force
control with M_des = 0 (5.8)-(5.13), direct force feedback (5.20), integral force
feedback (5.22). Each law is a function of its own frozen state, the measurement,
its parameters and dt; it returns the new state and a Cartesian command.

Conventions: spatial vectors [angular; linear], world frame. ``f`` is the wrench the
arm exerts on its environment (paper's f); a disturbance acting on the arm is -f.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from forcerig.controller.laws import cross3, rotation_error
from forcerig.errors import ConfigError

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]


def _diag6(name: str, v: object, *, positive: bool = False) -> Vec:
    a = np.asarray(v, dtype=float)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"expected 6 finite values, got {a.tolist()}", key=name)
    if np.any(a < 0) or (positive and np.any(a <= 0)):
        raise ConfigError(f"must be {'> 0' if positive else '>= 0'}, got {a.tolist()}",
                          key=name)
    return a


def rotvec_to_matrix(phi: Vec) -> Mat:
    """exp of a rotation vector (Rodrigues)."""
    angle = float(np.linalg.norm(phi))
    if angle < 1e-12:
        return np.eye(3)
    k = phi / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


# -- (4.1) the desired-impedance trajectory generator --------------------------------
@dataclass(frozen=True)
class Impedance:
    """M_des, D_des, K_des (diagonal, [rot x3; lin x3]), f_des at frame b, and b itself.

    ``r_tb`` is the vector from the tool tip to b in the tool frame (B != I when it is
    not zero: remote centre compliance). An axis with M_des = D_des = 0 is a pure
    spring (algebraic); with M_des = 0 it is first order (D_des > 0 needed).
    """

    m_des: Vec
    d_des: Vec
    k_des: Vec
    f_des: Vec
    r_tb: Vec = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "m_des", _diag6("controller.m_des", self.m_des))
        put(self, "d_des", _diag6("controller.d_des", self.d_des))
        put(self, "k_des", _diag6("controller.k_des", self.k_des))
        f = np.asarray(self.f_des, dtype=float)
        if f.shape != (6,) or not np.all(np.isfinite(f)):
            raise ConfigError(f"expected 6 finite values, got {f.tolist()}",
                              key="controller.f_des")
        put(self, "f_des", f)
        put(self, "r_tb", np.asarray(self.r_tb, dtype=float))
        dead = (self.m_des == 0) & (self.d_des == 0) & (self.k_des == 0)
        if np.any(dead):
            raise ConfigError("an axis with M_des = D_des = K_des = 0 has no impedance "
                              f"(axes {np.flatnonzero(dead).tolist()})", key="controller.d_des")


@dataclass(frozen=True)
class ImpedanceState:
    """Desired pose of frame b relative to its reference, and its velocity."""

    x: Vec  # [rotation vector; position offset], from x_ref
    v: Vec  # [angular; linear] velocity


def wrench_at(f_tip: Vec, p_tip: Vec, p_b: Vec) -> Vec:
    """B^T f: a wrench [torque; force] about the tip, moved to point b."""
    return np.concatenate([f_tip[:3] + cross3(p_tip - p_b, f_tip[3:]), f_tip[3:]])


def impedance_step(st: ImpedanceState, f_b: Vec, p: Impedance, dt: float) -> ImpedanceState:
    """(4.1) M_des a + D_des v + K_des (x - x_ref) = -(B^T f - f_des), one step of dt.

    Semi-implicit Euler on second-order axes, implicit Euler on first-order ones (so a
    small D_des does not make the generator itself unstable), algebraic on springs.
    """
    rhs = -(f_b - p.f_des)
    x, v = st.x.copy(), st.v.copy()
    second = p.m_des > 0
    first = ~second & (p.d_des > 0)
    spring = ~second & ~first
    if np.any(second):
        a = (rhs[second] - p.d_des[second] * v[second] - p.k_des[second] * x[second]) / \
            p.m_des[second]
        v[second] += dt * a
        x[second] += dt * v[second]
    if np.any(first):
        d, k = p.d_des[first], p.k_des[first]
        x_new = (x[first] + dt * rhs[first] / d) / (1 + dt * k / d)
        v[first] = (x_new - x[first]) / dt
        x[first] = x_new
    if np.any(spring):
        x_new = rhs[spring] / p.k_des[spring]
        v[spring] = (x_new - x[spring]) / dt
        x[spring] = x_new
    return ImpedanceState(x, v)


def desired_tip_pose(st: ImpedanceState, R_ref: Mat, p_b_ref: Vec, p: Impedance
                     ) -> tuple[Mat, Vec]:
    """The tip pose that puts frame b at the generator's pose: (R_des, p_tip_des)."""
    R = rotvec_to_matrix(st.x[:3]) @ R_ref
    p_b = p_b_ref + st.x[3:]
    return R, p_b - R @ p.r_tb


# -- task-space PD tracking (3.3b) with optional force compensation (4.2) ------------
def task_wrench(R: Mat, x: Vec, J: Mat, dq: Vec, R_d: Mat, x_d: Vec, kp: Vec, kv: Vec
                ) -> tuple[Vec, Vec]:
    """The Cartesian wrench of (3.3b): F = -K_p dx - K_v x' (tau = J^T F + k)."""
    dx = np.concatenate([rotation_error(R, R_d), x - x_d])
    return -kp * dx - kv * (J @ dq), dx


def force_compensation(f_meas: Vec, scale: float = 1.0, bias: Vec | None = None) -> Vec:
    """(4.2) the wrench added to tau_o: J^T f_appr, f_appr = scale f + bias.

    With ``scale = 1`` and no bias it is the exact compensation (no steady error for a
    constant f); otherwise the error is proportional to f - f_appr.
    """
    out = scale * f_meas
    return out if bias is None else out + bias


# -- Section V: force along n, position in the complement ----------------------------
def select(F_pos: Vec, n: Vec, F_E: float) -> Vec:
    """Position-control wrench with its component along n replaced by F_E n.

    The selection of (5.12): the columns of E span the complement of n (unitless, in
    the world frame at the tip), so F = E E^T F_pos + n F_E on the linear part.
    """
    t0, t1, t2, f0, f1, f2 = F_pos.tolist()  # plain floats: numpy's calls on 3-vectors
    n0, n1, n2 = n.tolist()                   # cost ~11 us here against ~3
    d = F_E - (n0 * f0 + n1 * f1 + n2 * f2)
    return np.array([t0, t1, t2, f0 + n0 * d, f1 + n1 * d, f2 + n2 * d])


@dataclass(frozen=True)
class ForceGains:
    """Gains of the force loop along n; f_des is the force the arm should exert."""

    f_des: float  # N, along n (into the surface)
    d_des: float = 0.0  # (5.13): N s/m
    kp: float = 0.0  # (5.13): N/m, the tracking PD along n
    kv: float = 0.0  # (5.13): N s/m
    k_f: float = 0.0  # (5.20): unitless; (5.22): 1/s

    def __post_init__(self) -> None:
        # K_F may have either sign here: (5.20) is defined, and its theory evaluated, for any
        # K_F (stable for |K_F| < 1); the rig's scenarios keep controller.k_f >= 0 (config)
        for name in ("d_des", "kp", "kv", "k_f"):
            v = getattr(self, name)
            if not np.isfinite(v) or (v < 0 and name != "k_f"):
                raise ConfigError(f"must be finite and >= 0, got {v}", key=f"controller.{name}")


@dataclass(frozen=True)
class ForceState:
    """The force loop's memory: x_des along n (5.11), or the force integral (5.22)."""

    x_des: float = 0.0  # m along n, relative to the start of contact control
    integral: float = 0.0  # N s


def impedance_force(st: ForceState, f_E: float, x_E: float, v_E: float, g: ForceGains,
                    dt: float) -> tuple[ForceState, float]:
    """(5.8) with M_des = 0 and (5.13): x_des' = -(f_E - f_des)/D_des, PD along n.

    F_E = -K_p (x_E - x_des) - K_v v_E: with the PD this is the PID of (5.13).
    """
    if g.d_des <= 0:
        raise ConfigError("impedance force control needs D_des > 0", key="controller.d_des")
    x_des = st.x_des - dt * (f_E - g.f_des) / g.d_des
    return ForceState(x_des, st.integral), -g.kp * (x_E - x_des) - g.kv * v_E


def direct_force(f_E: float, g: ForceGains) -> float:
    """(5.20) F_E = K_F (f_E - f_des) + f_des."""
    return g.k_f * (f_E - g.f_des) + g.f_des


def integral_force(st: ForceState, f_E: float, g: ForceGains, dt: float
                   ) -> tuple[ForceState, float]:
    """(5.22) F_E = f_des - K_F * integral(f_E - f_des) dt."""
    integral = st.integral + dt * (f_E - g.f_des)
    return ForceState(st.x_des, integral), g.f_des - g.k_f * integral


#: The force laws along n, by the name ``controller.law`` gives them.
NORMAL_FORCE_LAWS = ("force_impedance", "force_direct", "force_integral")


def normal_force(law: str, st: ForceState, f_E: float, x_E: float, v_E: float, g: ForceGains,
                 dt: float) -> tuple[ForceState, float]:
    """The force commanded along n by the law named ``law``: (5.13), (5.20) or (5.22).

    The one place the controller chooses a force law, every sample. The theories
    (``controller/theory_force.py``, the 1-D loop; ``rig/judging/contact_theory.py``, the
    whole arm) do not call it: they write the paper's equations themselves
    (``theory_force.paper_force``), and a test holds this law to them on random inputs,
    so that a wrong law here is a measurement that disagrees with its prediction.
    """
    if law == "force_impedance":
        return impedance_force(st, f_E, x_E, v_E, g, dt)
    if law == "force_direct":
        return st, direct_force(f_E, g)
    if law == "force_integral":
        return integral_force(st, f_E, g, dt)
    raise ConfigError(f"{law!r} is not a force law; allowed: {', '.join(NORMAL_FORCE_LAWS)}",
                      key="controller.law")
