"""The laws of Section V of Wen & Murphy (1991) as pure functions.

Force control along the surface normal n with position control in its complement (the
selection of (5.6)-(5.7) with E spanning the complement of n): impedance force control
with M_des = 0 (5.8)-(5.13), direct force feedback (5.20), integral force feedback
(5.22). Each law is a function of its own frozen state, the measurement, its gains and
dt; it returns the new state and the force commanded along n. Their theory is
``section5.theory`` (the 1-D force loop) and ``rig/judging/contact_theory.py`` (the
whole arm).

Conventions: spatial vectors [angular; linear], world frame. ``f`` is the wrench the
arm exerts on its environment (paper's f); a disturbance acting on the arm is -f.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from forcerig.errors import ConfigError

Vec = NDArray[np.float64]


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
    (``controller/section5/theory.py``, the 1-D loop; ``rig/judging/contact_theory.py``, the
    whole arm) do not call it: they write the paper's equations themselves
    (``section5.theory.paper_force``), and a test holds this law to them on random inputs,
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
