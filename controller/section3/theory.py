"""What the theory of Section III predicts for a scenario.

- (3.5): the joint-PD steady state theta_ss solving K_p (theta - theta_d) + J^T(theta) f = 0.
- (3.9b): the task-PD steady error x_ss - x_d = -K_p^-1 f, whatever the configuration.
- (3.10): the hybrid law's steady state, solving the same balance with the extra
  spring K_p1 at the point of disturbance.
- (3.11): for a bounded time-varying force the motion is ultimately bounded, the bound
  proportional to the force's variation; the linearised closed loop about the steady
  state, M(theta) d'' + D d' + K d = J^T F(t), gives that bound for a sinusoid.

Here f is the force the arm exerts (paper's (2.1)); a disturbance F acting *on* the
arm is f = -F. All functions are pure: model, gains and force in, numbers out.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import root

from forcerig.controller.arm_model import ArmModel
from forcerig.errors import RigError

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]
# (q, dq) -> (tau, err), as built by controller.lawbook.paper.build_law
Law = Callable[[Vec, Vec], tuple[Vec, Vec]]


def _solve(fun: Callable[[Vec], Vec], q0: Vec, what: str) -> Vec:
    for method in ("hybr", "lm"):  # lm when Powell's method stalls (it does for (3.3b))
        sol = root(fun, q0, method=method, options={"xtol": 1e-13})
        if sol.success and np.max(np.abs(fun(sol.x))) < 1e-8:
            return np.asarray(sol.x, dtype=float)
    raise RigError(f"{what}: no steady state found ({sol.message})")


def theta_ss_joint_pd(model: ArmModel, q_d: Vec, kp: Vec, F: Vec, point: str) -> Vec:
    """(3.5) theta_ss with K_p(theta_ss - theta_d) + J^T(theta_ss) f = 0, f = -F."""

    def residual(q: Vec) -> Vec:
        J = model.point_jacobian(q, point)[3:, :]
        return kp * (q - q_d) - J.T @ F

    return _solve(residual, q_d.copy(), "(3.5)")


def theta_ss_linear(model: ArmModel, q_d: Vec, kp: Vec, F: Vec, point: str) -> Vec:
    """(3.9a) read with J at theta_d: theta_d - K_p^-1 J^T(theta_d) f (first order)."""
    J = model.point_jacobian(q_d, point)[3:, :]
    return q_d + (J.T @ F) / kp


def dx_ss_task_pd(kp_task: Vec, F: Vec) -> Vec:
    """(3.9b) tip position error x_ss - x_d = -K_p^-1 f = K_p^-1 F (linear part)."""
    return F / kp_task[3:]


def theta_ss_law(model: ArmModel, law: Law, q0: Vec, F: Vec, point: str) -> Vec:
    """The equilibrium of any law: tau_law(theta, 0) - k(theta) + J^T(theta) F = 0.

    For (3.3b) and (3.10) this is the balance that (3.9b) and its hybrid analogue
    state; solved numerically it also holds where the closed forms are first order.
    """

    def residual(q: Vec) -> Vec:
        tau, _ = law(q, np.zeros(len(q)))
        J = model.point_jacobian(q, point)[3:, :]
        return tau - model.gravity(q) + J.T @ F

    return _solve(residual, q0.copy(), "steady state")


def linearise(model: ArmModel, law: Law, q_eq: Vec, F: Vec, point: str,
              h: float = 1e-6) -> tuple[Mat, Mat, Mat]:
    """(M, D, K) of the closed loop linearised about q_eq (with the constant force F).

    M d'' + D d' + K d = J^T dF. K includes the geometric stiffness of F and the
    gravity mismatch (zero when the model is exact); found by central differences.
    """

    def static(q: Vec) -> Vec:
        tau, _ = law(q, np.zeros(len(q)))
        J = model.point_jacobian(q, point)[3:, :]
        return tau - model.gravity(q) + J.T @ F

    n = len(q_eq)  # the arm's joints
    K = np.zeros((n, n))
    D = np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        K[:, i] = -(static(q_eq + e) - static(q_eq - e)) / (2 * h)
        D[:, i] = -(law(q_eq, e)[0] - law(q_eq, -e)[0]) / (2 * h)
    return model.mass_matrix(q_eq), D, K


def sinusoid_bound(model: ArmModel, law: Law, q_eq: Vec, F_mean: Vec, F_amp: Vec,
                   freq_hz: float, point: str) -> float:
    """(3.11) the ultimate bound of |x_point - x_point,ss| for F_mean + F_amp sin(wt).

    Linearised steady response: the peak over one period of the point's displacement.
    """
    M, D, K = linearise(model, law, q_eq, F_mean, point)
    w = 2 * np.pi * freq_hz
    J = model.point_jacobian(q_eq, point)[3:, :]
    Z = -w * w * M + 1j * w * D + K
    X = J @ np.linalg.solve(Z, J.T @ F_amp)  # complex amplitude of the point's motion
    phases = np.linspace(0, 2 * np.pi, 721)
    return float(max(np.linalg.norm(np.real(X * np.exp(1j * p))) for p in phases))


def closed_loop_poles(M: Mat, D: Mat, K: Mat) -> NDArray[np.complex128]:
    """Eigenvalues of the linearised continuous-time closed loop."""
    n = len(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)],
                  [-np.linalg.solve(M, K), -np.linalg.solve(M, D)]])
    return np.linalg.eigvals(A)


def without_self_motion(poles: NDArray[np.complex128], n_free: int, tol: float = 1e-4
                        ) -> NDArray[np.complex128]:
    """A sampled loop's poles without the ``n_free`` neutral ones of a redundant arm's
    self-motion. Under a task-space law an arm of n > 6 joints holds its tip, not where
    along the null space of J its joints rest: that position has no restoring force, so
    n - 6 poles sit at z = 1 (its velocity is damped: ``controller.kv_null``). They say
    nothing of the loop's stability and are not counted; only poles within ``tol`` of 1
    are taken for them."""
    if n_free <= 0:
        return poles
    near = np.argsort(np.abs(poles - 1.0))[:n_free]
    return np.delete(poles, [i for i in near if abs(poles[i] - 1.0) < tol])


def sampled_poles(M: Mat, D: Mat, K: Mat, dt: float, delay: int) -> NDArray[np.complex128]:
    """Poles of the loop sampled at dt with the torque applied ``delay`` samples late.

    Plant: DART's semi-implicit Euler (v+ = v + dt M^-1 tau, q+ = q + dt v+); the
    controller's torque -K q - D v computed at step k is applied at step k + delay.
    Stable iff every pole lies inside the unit circle.
    """
    n = len(M)  # the arm's joints
    Minv = np.linalg.inv(M)
    # state: [q, v, u_1 .. u_delay] where u_i is the torque computed i steps ago
    size = 2 * n + delay * n
    A = np.zeros((size, size))
    Kq = -K
    Kv = -D
    # torque applied this step
    if delay == 0:
        applied_q, applied_v, applied_u = Kq, Kv, None
    else:
        applied_q = applied_v = None
        applied_u = delay - 1
    # v+ = v + dt Minv tau ; q+ = q + dt v+
    iq, iv = slice(0, n), slice(n, 2 * n)
    A[iv, iv] = np.eye(n)
    if applied_u is None:
        A[iv, iq] += dt * Minv @ applied_q
        A[iv, iv] += dt * Minv @ applied_v
    else:
        iu = slice(2 * n + applied_u * n, 2 * n + (applied_u + 1) * n)
        A[iv, iu] = dt * Minv
    A[iq, iq] = np.eye(n)
    A[iq, :] += dt * A[iv, :]
    if delay > 0:
        # u_0+ = controller output now; u_i+ = u_{i-1}
        A[2 * n:3 * n, iq] = Kq
        A[2 * n:3 * n, iv] = Kv
        for i in range(1, delay):
            A[2 * n + i * n:2 * n + (i + 1) * n, 2 * n + (i - 1) * n:2 * n + i * n] = np.eye(n)
    return np.linalg.eigvals(A)
