"""The laws of Section IV of Wen & Murphy (1991) as pure functions.

The desired-impedance trajectory generator (4.1), whose pose a stable tracking law (the
task PD of (3.3b), ``section3.laws.task_wrench``) follows, and force compensation (4.2).
Each law is a function of its own frozen state, the measurement, its parameters and dt;
it returns the new state and a Cartesian command. What the theory predicts of them is
held in the catalogue of the paper's claims (``rig/judging/claims.py``, the IV rows).

Conventions: spatial vectors [angular; linear], world frame. ``f`` is the wrench the
arm exerts on its environment (paper's f); a disturbance acting on the arm is -f.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from forcerig.controller.section3.laws import cross3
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


# -- (4.2) force compensation ----------------------------------------------------------
def force_compensation(f_meas: Vec, scale: float = 1.0, bias: Vec | None = None) -> Vec:
    """(4.2) the wrench added to tau_o: J^T f_appr, f_appr = scale f + bias.

    With ``scale = 1`` and no bias it is the exact compensation (no steady error for a
    constant f); otherwise the error is proportional to f - f_appr.
    """
    out = scale * f_meas
    return out if bias is None else out + bias
