"""The control laws of Wen & Murphy (1991), Section III, as pure functions.

Each law maps the arm's state and the model terms it needs (gravity load, Jacobians,
forward kinematics, all computed by the caller from its model of the arm) to a joint
torque. No I/O, no clock, no globals: a law is tested by fixing its inputs and
checking one output.

Sign conventions follow the paper: spatial vectors are [angular; linear]; the arm's
dynamics are M q'' + C q' + k(q) = tau - J^T f (2.1), f being the force the arm
exerts on the environment, so an external force F on the arm is f = -F.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from forcerig.errors import ConfigError


def cross3(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """a x b for 3-vectors. ``np.cross`` costs ~25 us a call (axis handling) where this
    costs ~2: it was a third of the controller's CPU per step."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]


def _vec(name: str, v: object, n: int, *, nonneg: bool = False) -> Vec:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise ConfigError(f"expected {n} values, got shape {a.shape}", key=name)
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"must be finite, got {a.tolist()}", key=name)
    if nonneg and np.any(a < 0):
        raise ConfigError(f"gains must be >= 0, got {a.tolist()}", key=name)
    return a


@dataclass(frozen=True)
class JointPD:
    """Gains and set point of the joint-space PD + gravity law (3.3a)."""

    q_d: Vec  # rad
    kp: Vec  # N m / rad, diagonal of K_p
    kv: Vec  # N m s / rad, diagonal of K_v

    def __post_init__(self) -> None:
        # the arm's joints: the length two of the three agree on (the odd one is named)
        sizes = [np.size(self.q_d), np.size(self.kp), np.size(self.kv)]
        n = max(sizes, key=sizes.count)
        object.__setattr__(self, "q_d", _vec("controller.q_d", self.q_d, n))
        object.__setattr__(self, "kp", _vec("controller.kp", self.kp, n, nonneg=True))
        object.__setattr__(self, "kv", _vec("controller.kv", self.kv, n, nonneg=True))
        if np.any(self.kp <= 0):
            raise ConfigError("K_p must be positive definite (every kp > 0)", key="controller.kp")


def joint_pd(q: Vec, dq: Vec, k: Vec, p: JointPD) -> tuple[Vec, Vec]:
    """(3.3a) tau = -K_p (q - q_d) - K_v q' + k(q).

    Returns (tau, the error q - q_d).
    """
    err = q - p.q_d
    return -p.kp * err - p.kv * dq + k, err


@dataclass(frozen=True)
class TaskPD:
    """Set pose and gains of the task-space PD + gravity law (3.3b)."""

    R_d: NDArray[np.float64]  # desired tool orientation, world
    x_d: Vec  # desired tip position, world, m
    kp: Vec  # [N m/rad x3; N/m x3], diagonal of K_p
    kv: Vec  # [N m s/rad x3; N s/m x3], diagonal of K_v

    def __post_init__(self) -> None:
        R_d = np.asarray(self.R_d, dtype=float)
        if R_d.shape != (3, 3) or not np.all(np.isfinite(R_d)) or not np.allclose(
                R_d @ R_d.T, np.eye(3), atol=1e-9) or np.linalg.det(R_d) < 0:
            raise ConfigError("must be a 3x3 rotation matrix", key="controller.R_d")
        object.__setattr__(self, "R_d", R_d)
        object.__setattr__(self, "x_d", _vec("controller.x_d", self.x_d, 3))
        object.__setattr__(self, "kp", _vec("controller.kp_task", self.kp, 6, nonneg=True))
        object.__setattr__(self, "kv", _vec("controller.kv_task", self.kv, 6, nonneg=True))
        if np.any(self.kp <= 0):
            raise ConfigError("K_p must be positive definite", key="controller.kp_task")


def rotation_error(R: NDArray[np.float64], R_d: NDArray[np.float64]) -> Vec:
    """Orientation error as the rotation vector of R R_d^T (world frame), rad.

    It is zero iff R = R_d and, to first order, its rate is the angular velocity, so
    it pairs with the angular rows of the geometric Jacobian.

    In plain floats: the numpy form (a 3x3 product, a trace, a norm, an arctan2) cost
    ~24 us a call against ~4, and every task-space law calls it once a step.
    """
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = R.tolist()
    (d0, d1, d2), (e0, e1, e2), (f0, f1, f2) = R_d.tolist()
    # E = R R_d^T: E_ij = (row i of R) . (row j of R_d)
    e00 = a0 * d0 + a1 * d1 + a2 * d2
    e11 = b0 * e0 + b1 * e1 + b2 * e2
    e22 = c0 * f0 + c1 * f1 + c2 * f2
    c = (e00 + e11 + e22 - 1.0) / 2.0  # cos(angle)
    wx = ((c0 * e0 + c1 * e1 + c2 * e2) - (b0 * f0 + b1 * f1 + b2 * f2)) / 2.0  # E21 - E12
    wy = ((a0 * f0 + a1 * f1 + a2 * f2) - (c0 * d0 + c1 * d1 + c2 * d2)) / 2.0  # E02 - E20
    wz = ((b0 * d0 + b1 * d1 + b2 * d2) - (a0 * e0 + a1 * e1 + a2 * e2)) / 2.0  # E10 - E01
    s = math.sqrt(wx * wx + wy * wy + wz * wz)  # sin(angle)
    if s < 1e-12 and c < 0:
        return _axis_pi(R @ R_d.T)
    if s < 1e-300:
        return np.zeros(3)
    # atan2 keeps full precision for small angles, where arccos(c) loses it
    k = math.atan2(s, c) / s
    return np.array([wx * k, wy * k, wz * k])


def _axis_pi(E: NDArray[np.float64]) -> Vec:
    # rotation by pi: E = 2 n n^T - I
    n = np.sqrt(np.clip((np.diag(E) + 1.0) / 2.0, 0.0, None))
    i = int(np.argmax(n))
    n = (E[:, i] + np.eye(3)[:, i]) / (2.0 * n[i])
    return n / np.linalg.norm(n) * np.pi


def task_pd(
    R: NDArray[np.float64], x: Vec, J: NDArray[np.float64], dq: Vec, k: Vec, p: TaskPD
) -> tuple[Vec, Vec]:
    """(3.3b) tau = -J^T K_p dx - J^T K_v x' + k(q), with x' = J q'.

    ``J`` is the 6x6 geometric Jacobian of the tip [angular; linear]; ``dx`` stacks the
    orientation error and the tip position error. Returns (tau, dx).
    """
    dx = np.concatenate([rotation_error(R, p.R_d), x - p.x_d])
    return -J.T @ (p.kp * dx) - J.T @ (p.kv * (J @ dq)) + k, dx


@dataclass(frozen=True)
class Hybrid:
    """The hybrid joint PD + disturbance-point PD law (3.10)."""

    joint: JointPD
    x1_d: Vec  # desired position of the point of disturbance, world, m
    kp1: Vec  # N/m, diagonal of K_p1
    kv1: Vec  # N s/m, diagonal of K_v1

    def __post_init__(self) -> None:
        object.__setattr__(self, "x1_d", _vec("controller.x1_d", self.x1_d, 3))
        object.__setattr__(self, "kp1", _vec("controller.kp1", self.kp1, 3, nonneg=True))
        object.__setattr__(self, "kv1", _vec("controller.kv1", self.kv1, 3, nonneg=True))


def hybrid(
    q: Vec, dq: Vec, k: Vec, x1: Vec, J1: NDArray[np.float64], p: Hybrid
) -> tuple[Vec, Vec]:
    """(3.10) tau = -K_p dq - K_v q' - J1^T (K_p1 dx1 + K_v1 x1') + k(q).

    ``x1`` and ``J1`` (3x6, linear rows) are the position and Jacobian of the point of
    disturbance. Returns (tau, [q - q_d; x1 - x1_d]).
    """
    tau_j, err = joint_pd(q, dq, k, p.joint)
    dx1 = x1 - p.x1_d
    return tau_j - J1.T @ (p.kp1 * dx1 + p.kv1 * (J1 @ dq)), np.concatenate([err, dx1])


# -- (3.3b)'s wrench, for the task-space laws of Sections IV and V -------------------
def task_wrench(R: Mat, x: Vec, J: Mat, dq: Vec, R_d: Mat, x_d: Vec, kp: Vec, kv: Vec
                ) -> tuple[Vec, Vec]:
    """The Cartesian wrench of (3.3b): F = -K_p dx - K_v x' (tau = J^T F + k)."""
    dx = np.concatenate([rotation_error(R, R_d), x - x_d])
    return -kp * dx - kv * (J @ dq), dx


# -- a redundant arm's self-motion, under the task-space laws ---------------------------
def null_space_damping(J: Mat, dq: Vec, kv_null: float, damping: float = 1e-6) -> Vec:
    """Not the paper's (its arm has six joints, so J is square): on an arm with n > 6
    joints, a task-space law tau = J^T F + k leaves the self-motion -- q' in the null space
    of J, n - 6 dimensions -- without any damping, and it drifts. This torque damps it,
    tau_N = -K_N (I - J^+ J) q', with J^+ = J^T (J J^T + damping^2 I)^-1 (damped least
    squares, for a J near a singularity) and K_N = ``kv_null`` (N m s/rad). It acts in the
    null space of J only (to first order it adds no task-space force), so the paper's
    analysis of the task along J is untouched.
    """
    JJt = J @ J.T  # J^+ J q' = J^T (J J^T + damping^2 I)^-1 (J q'): one 6x6 solve
    task = J.T @ np.linalg.solve(JJt + damping * damping * np.eye(len(JJt)), J @ dq)
    return -kv_null * (dq - task)
