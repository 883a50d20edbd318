"""The Section V theory applied to a scenario: the 1-D force loop at its contact pose.

Bridges a scenario to ``controller.section5.theory``: the arm's effective mass along the
force direction n at the contact configuration, (n^T J M^-1 J^T n)^-1; the
environment (a ``wall`` is rigid, K_E = inf); the law's gains; and the loop's delay in
samples. The F/T sensor sits between the tool and the flange, so it feels the tool's
inertia: the tool's mass is moved from the arm's side of the loop to the surface's.
Also the steady state of joint PD in contact with a spring surface, (5.4)-(5.5), and
a whole-arm sampled model (six joints, the position loop of the other directions
included) that the 1-D loop approximates.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.optimize import root

from forcerig.arm import TIP_RADIUS
from forcerig.controller.runner import controller_model
from forcerig.controller.section3 import laws as laws3
from forcerig.controller.section3 import theory as s3theory
from forcerig.controller.section5 import laws as laws5
from forcerig.controller.section5 import theory as tf
from forcerig.errors import RigError
from forcerig.rig.scenario import Scenario, loop_delay_steps


def force_direction(scen: Scenario) -> np.ndarray:
    """n: into the surface (minus its outward normal), unit."""
    n = -np.asarray(scen.environment.normal, dtype=float)
    return n / np.linalg.norm(n)


def force_loop(scen: Scenario) -> tf.ForceLoop:
    """The 1-D plant of the force direction at the contact configuration q_d."""
    model = controller_model(scen)
    q = np.asarray(scen.controller.q_d, dtype=float)
    J = model.point_jacobian(q, "tip")
    lam_inv = J @ np.linalg.solve(model.mass_matrix(q), J.T)
    n = force_direction(scen)
    m_eff = 1.0 / float(n @ lam_inv[3:, 3:] @ n)
    m_tool = scen.plant.tool_mass
    e = scen.environment
    if e.kind == "wall":
        return tf.ForceLoop(m_eff - m_tool, 0.0, 0.0, math.inf)
    return tf.ForceLoop(m_eff - m_tool, e.m_e + m_tool, e.d_e, e.k_e)


def gains(scen: Scenario) -> tf.ImpedanceGains | tf.DirectGains | tf.IntegralGains:
    """The law's gains along n."""
    c = scen.controller
    if c.law == "force_impedance":
        return tf.ImpedanceGains(c.kp_n, c.kv_n, c.d_des_n)
    if c.law == "force_direct":
        return tf.DirectGains(c.k_f)
    if c.law == "force_integral":
        return tf.IntegralGains(c.k_f)
    raise RigError(f"{c.law!r} is not a force law")


def force_prediction(scen: Scenario) -> dict[str, Any]:
    """Continuous (paper) and sampled-data (rig) predictions for a force scenario."""
    loop = force_loop(scen)
    g = gains(scen)
    c = scen.controller
    dt, d = scen.run.dt, loop_delay_steps(scen)
    out: dict[str, Any] = {"m_eff (arm side), kg": loop.m_eff, "K_E, N/m": loop.K_E,
                           "delay, samples": d, "k_f": c.k_f, "d_des_n": c.d_des_n}
    if isinstance(g, tf.ImpedanceGains):
        out["characteristic polynomial (5.13), s^3..s^0"] = tf.char_poly_impedance(
            loop, g).tolist()
    elif isinstance(g, tf.IntegralGains):
        out["characteristic polynomial (5.23), s^3..s^0"] = tf.char_poly_integral(
            loop, g).tolist()
    out["stable (continuous)"] = bool(tf.continuous_stable(loop, g))
    radius_1d = tf.sampled_radius(loop, g, dt, d)
    out["spectral radius, 1-D sampled"] = radius_1d
    # the sampled-data verdict: the whole arm on a spring surface (the coupling of (5.16)
    # matters there), the 1-D loop on a rigid one (the arm cannot move along n)
    radius = radius_1d if loop.rigid else arm_radius(scen)
    out["spectral radius (sampled)"] = radius
    out["stable (sampled-data)"] = bool(radius < 1.0)
    if isinstance(g, tf.ImpedanceGains):
        if not loop.rigid:
            out["min stable D_des (5.13) Routh-Hurwitz, N s/m"] = tf.min_stable_d_des(
                loop.m_eff, loop.M_E, loop.D_E, loop.K_E, g.Kp, g.Kv)
        out["min stable D_des, 1-D sampled, N s/m"] = tf.sampled_min_d_des(
            loop, g.Kp, g.Kv, dt, d)
        out["min stable D_des, sampled-data, N s/m"] = (
            out["min stable D_des, 1-D sampled, N s/m"] if loop.rigid
            else arm_threshold(scen, 1e-2, 1e4, stable_above=True))
    elif isinstance(g, tf.IntegralGains):
        out["max stable K_F (5.23) Routh-Hurwitz, 1/s"] = (
            math.inf if loop.rigid else tf.max_stable_kf_integral(
                loop.m_eff, loop.M_E, loop.D_E, loop.K_E))
        out["max stable K_F, 1-D sampled, 1/s"] = tf.sampled_max_kf_integral(loop, dt, d)
        out["max stable K_F, sampled-data, 1/s"] = (
            out["max stable K_F, 1-D sampled, 1/s"] if loop.rigid
            else arm_threshold(scen, 1e-3, 1e4, stable_above=False))
    else:
        out["growth per sample (5.20)"] = tf.growth_per_sample_direct(g.K_F, d)
    return out


def sampled_force_radius(scen: Scenario) -> float:
    """The sampled-data verdict's spectral radius alone (< 1: stable), as
    :func:`force_prediction` judges: the 1-D loop on a rigid surface, the whole arm on a
    spring one."""
    loop = force_loop(scen)
    if loop.rigid:
        return tf.sampled_radius(loop, gains(scen), scen.run.dt, loop_delay_steps(scen))
    return arm_radius(scen)


def contact_pd_steady_state(scen: Scenario) -> dict[str, Any]:
    """(5.4)-(5.5): joint PD pressing a spring surface: K_p (theta - theta_d) = J^T k_c.

    The surface (outward normal N through ``point``) is compressed by the tip sphere
    (radius r) by pen = r - N.(tip - point); it pushes back on the arm with K_E pen N.
    """
    model = controller_model(scen)
    c, e = scen.controller, scen.environment
    N = np.asarray(e.normal, dtype=float)
    N /= np.linalg.norm(N)
    point = np.asarray(e.point, dtype=float)
    q_d = np.asarray(c.q_d, dtype=float)
    kp = c.kp_scale * np.asarray(c.kp)

    def pen(q: np.ndarray) -> float:
        return max(0.0, TIP_RADIUS - float(N @ (model.point_position(q, "tip") - point)))

    def residual(q: np.ndarray) -> np.ndarray:
        J = model.point_jacobian(q, "tip")[3:, :]
        return kp * (q - q_d) - J.T @ (e.k_e * pen(q) * N)

    sol = root(residual, q_d, method="hybr", options={"xtol": 1e-13})
    if not sol.success or np.max(np.abs(residual(sol.x))) > 1e-8:
        raise RigError(f"(5.5): no steady state found ({sol.message})")
    th = np.asarray(sol.x)
    return {"theta_ss (5.5)": th.tolist(), "contact force (5.4), N": e.k_e * pen(th),
            "surface displacement, m": pen(th)}


# -- the whole arm, linearised and sampled: the coupling the 1-D model leaves out ----
class ArmContact:
    """The whole arm in contact, linearised about q_d, split at its two links.

    The 1-D loop of the paper (and of ``force_loop``) assumes the position-controlled
    directions do not touch the force direction; through (J M^-1 J^T)^-1 they do
    (5.16). Here every joint of the arm is kept: the task PD (3.3b) on the complement of
    n, the force law along n, the surface rigidly coupled to the tip along n (mass M_E,
    explicit spring K_E and damper D_E), the F/T reading = the force on the surface plus
    the tool's inertia along n, DART's semi-implicit Euler. :meth:`control` is the
    controller's answer to one state and one F/T reading, :meth:`plant` one step of the
    arm under the torque applied: the fixed-delay loop (:func:`_arm_step_matrix`) and a
    run's own timing (``rig.judging.timing``) are both made of these two. ``value``
    overrides the law's gain (K_F or D_des). Deviations from the equilibrium: f_des = 0.
    """

    def __init__(self, scen: Scenario, value: float | None = None) -> None:
        model = controller_model(scen)
        c, e = scen.controller, scen.environment
        q = np.asarray(c.q_d, dtype=float)
        self.M = M = model.mass_matrix(q)
        self.J = J = model.point_jacobian(q, "tip")
        self.nj = nj = len(q)  # the arm's joints
        self.n = n = force_direction(scen)
        self.Jn = Jn = n @ J[3:, :]  # 1 x nj
        self.dt = scen.run.dt
        self.rigid = rigid = e.kind == "wall"
        self.K_E = 0.0 if rigid else e.k_e
        self.D_E = 0.0 if rigid else e.d_e
        self.M_E = M_E = 0.0 if rigid else e.m_e
        self.kp = c.kp_scale * np.asarray(c.kp_task)
        self.kv = np.asarray(c.kv_task)
        self.kv_null = c.kv_null
        self.P = np.eye(3) - np.outer(n, n)
        self.law = c.law
        gain = value if value is not None else (c.d_des_n if c.law == "force_impedance"
                                                else c.k_f)
        self.m_tool = scen.plant.tool_mass
        self.Mt = M + M_E * np.outer(Jn, Jn)
        if rigid:  # the tip cannot move along n: project the motion onto Jn q = 0
            Minv_Jn = np.linalg.solve(M, Jn)
            self.Nproj = np.eye(nj) - np.outer(Minv_Jn, Jn) / float(Jn @ Minv_Jn)
            self.Jn_Minv_Jn = float(Jn @ Minv_Jn)
        self.g_n = laws5.ForceGains(0.0, d_des=gain, kp=c.kp_n, kv=c.kv_n, k_f=gain)

    def control(self, dq: np.ndarray, v: np.ndarray, f: float, memory: float
                ) -> tuple[float, np.ndarray]:
        """(the law's memory after, tau): the controller at a state (dq, v) and reading f."""
        J, n = self.J, self.n
        x_n, v_n = float(self.Jn @ dq), float(self.Jn @ v)
        F_pos = -self.kp * (J @ dq) - self.kv * (J @ v)
        # the force law along n as the paper writes it (deviations: f_des = 0)
        memory, F_E = tf.paper_force(self.law, memory, f, x_n, v_n, self.g_n, self.dt)
        F = F_pos.copy()
        F[3:] = self.P @ F_pos[3:] + n * F_E
        tau = J.T @ F
        if self.nj > 6:  # a redundant arm's self-motion, damped as the controller does
            tau = tau + laws3.null_space_damping(J, v, self.kv_null)
        return memory, tau

    def plant(self, dq: np.ndarray, v: np.ndarray, applied: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, float]:
        """(dq, v, f) after one step under the torque ``applied``."""
        Jn, dt = self.Jn, self.dt
        if self.rigid:
            # the contact supplies whatever keeps Jn a = 0; f is that force
            a_free = np.linalg.solve(self.M, applied)
            a = self.Nproj @ a_free
            f_new = float(Jn @ a_free) / self.Jn_Minv_Jn
        else:
            x_n, v_n = float(Jn @ dq), float(Jn @ v)
            a = np.linalg.solve(self.Mt, applied - Jn * (self.K_E * x_n + self.D_E * v_n))
            a_n = float(Jn @ a)
            f_new = (self.M_E * a_n + self.D_E * v_n + self.K_E * x_n + self.m_tool * a_n)
        v_new = v + dt * a
        return dq + dt * v_new, v_new, f_new


def _arm_step_matrix(scen: Scenario, value: float | None = None) -> np.ndarray:
    """The closed loop z_{k+1} = A z_k of the whole arm in contact (:class:`ArmContact`),
    the command applied ``loop_delay_steps`` samples late, as the rig runs it."""
    arm = ArmContact(scen, value)
    nj = arm.nj
    d = loop_delay_steps(scen)
    size = nj + nj + 1 + 1 + nj * d  # [dq, v, f, the law's memory, the torques in flight]
    A = np.zeros((size, size))
    for i in range(size):
        z = np.zeros(size)
        z[i] = 1.0
        dq, v, f, cst = z[:nj], z[nj:2 * nj], z[2 * nj], z[2 * nj + 1]
        queue = [z[2 * nj + 2 + nj * j: 2 * nj + 2 + nj * (j + 1)] for j in range(d)]
        cst_new, tau = arm.control(dq, v, f, cst)
        applied = queue[-1] if d else tau
        queue = [tau, *queue[:-1]] if d else []
        dq_new, v_new, f_new = arm.plant(dq, v, applied)
        A[:, i] = np.concatenate([dq_new, v_new, [f_new, cst_new], *queue])
    return A


def arm_radius(scen: Scenario, value: float | None = None) -> float:
    """Spectral radius of the whole-arm sampled loop (< 1: stable); a redundant arm's
    neutral self-motion is not counted (``section3.theory.without_self_motion``)."""
    poles = np.linalg.eigvals(_arm_step_matrix(scen, value))
    poles = s3theory.without_self_motion(poles, len(scen.controller.q_d) - 6)
    return float(np.max(np.abs(poles)))


def arm_threshold(scen: Scenario, lo: float, hi: float, stable_above: bool) -> float:
    """The gain where the whole-arm sampled loop changes stability, by bisection."""
    s_val, u_val = (hi, lo) if stable_above else (lo, hi)
    if arm_radius(scen, s_val) >= 1 or arm_radius(scen, u_val) < 1:
        return math.nan
    for _ in range(40):
        mid = math.sqrt(s_val * u_val)
        if arm_radius(scen, mid) < 1:
            s_val = mid
        else:
            u_val = mid
    return math.sqrt(s_val * u_val)
