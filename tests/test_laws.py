"""The Section III control laws of ``controller.section3.laws`` against hand-computed values.

Each law is a pure function, so it is tested by fixing small hand-made inputs (diagonal
gains, a made-up Jacobian) and checking the torque it returns against the paper's
formula worked out by hand in the test. ``rotation_error`` is checked against rotation
vectors built with scipy (an independent implementation of the exponential map).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from forcerig.controller.section3.laws import (
    Hybrid,
    JointPD,
    TaskPD,
    hybrid,
    joint_pd,
    rotation_error,
    task_pd,
)
from forcerig.errors import ConfigError

KP = np.array([100.0, 200.0, 50.0, 10.0, 5.0, 2.0])
KV = np.array([10.0, 20.0, 5.0, 1.0, 0.5, 0.2])
Q_D = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.4])

# A made-up 6x6 "Jacobian" [angular; linear] with a few easy entries.
J_MADE_UP = np.array([
    [0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
    [0.0, 2.0, 1.0, 0.0, 0.0, 0.0],
    [0.5, 0.0, 0.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, -1.0, 0.0, 0.0, 0.0],
])


def rot(v) -> np.ndarray:
    """Rotation matrix of a rotation vector (scipy, independent of the code under test)."""
    return Rotation.from_rotvec(np.asarray(v, dtype=float)).as_matrix()


# ---- joint_pd (3.3a) -----------------------------------------------------------------


def test_joint_pd_matches_hand_computed_torque():
    p = JointPD(Q_D, KP, KV)
    q = Q_D + np.array([0.01, 0.0, -0.02, 0.1, 0.0, 0.0])
    dq = np.array([0.0, 0.5, 0.0, 0.0, -1.0, 2.0])
    k = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    tau, err = joint_pd(q, dq, k, p)
    # tau_i = -kp_i (q_i - qd_i) - kv_i dq_i + k_i, worked out per joint:
    expected = np.array([
        -100.0 * 0.01 + 1.0,  # -1 + 1
        -20.0 * 0.5 + 2.0,  # -10 + 2
        -50.0 * -0.02 + 3.0,  # 1 + 3
        -10.0 * 0.1 + 4.0,  # -1 + 4
        -0.5 * -1.0 + 5.0,  # 0.5 + 5
        -0.2 * 2.0 + 6.0,  # -0.4 + 6
    ])
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(err, [0.01, 0.0, -0.02, 0.1, 0.0, 0.0], atol=1e-15)


def test_joint_pd_at_set_point_at_rest_is_pure_gravity_compensation():
    p = JointPD(Q_D, KP, KV)
    k = np.array([0.0, 31.5, -7.25, 0.1, 0.0, 0.0])
    tau, err = joint_pd(Q_D.copy(), np.zeros(6), k, p)
    np.testing.assert_array_equal(tau, k)
    np.testing.assert_array_equal(err, np.zeros(6))


# ---- task_pd (3.3b) ------------------------------------------------------------------


def test_task_pd_position_error_only_matches_hand_computed_torque():
    R_d = rot([0.2, -0.1, 0.4])
    x_d = np.array([0.5, 0.1, 0.3])
    kp = np.array([10.0, 10.0, 10.0, 1000.0, 2000.0, 3000.0])
    kv = np.array([1.0, 1.0, 1.0, 100.0, 100.0, 100.0])
    p = TaskPD(R_d, x_d, kp, kv)
    x = x_d + np.array([0.01, 0.0, -0.02])
    k = np.array([0.5, 0.0, 0.0, 0.0, 0.0, -0.5])
    tau, dx = task_pd(R_d.copy(), x, J_MADE_UP, np.zeros(6), k, p)
    np.testing.assert_allclose(dx, [0.0, 0.0, 0.0, 0.01, 0.0, -0.02], atol=1e-12)
    # K_p dx = [0, 0, 0, 10, 0, -60]; tau = -J^T (K_p dx) + k: only rows 3 (linear x)
    # and 5 (linear z) of J matter. Row 3 = [0, 2, 1, 0, 0, 0], row 5 = [0, 1, -1, 0, 0, 0]
    # J^T K_p dx = 10 * row3 - 60 * row5 = [0, 20 - 60, 10 + 60, 0, 0, 0]
    expected = -np.array([0.0, -40.0, 70.0, 0.0, 0.0, 0.0]) + k
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-9)


def test_task_pd_velocity_term_is_minus_jt_kv_j_dq():
    R_d = np.eye(3)
    x_d = np.zeros(3)
    kp = np.full(6, 7.0)
    kv = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    p = TaskPD(R_d, x_d, kp, kv)
    dq = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    tau, dx = task_pd(np.eye(3), np.zeros(3), J_MADE_UP, dq, np.zeros(6), p)
    np.testing.assert_array_equal(dx, np.zeros(6))
    # x' = J dq = column 0 of J = [0, 0, 1, 0, 0.5, 0]; K_v x' = [0, 0, 3, 0, 2.5, 0]
    # J^T K_v x' = 3 * row2 + 2.5 * row4 = 3 [1,0,0,0,0,1] + 2.5 [0.5,0,0,0,0,0]
    expected = -np.array([3.0 + 1.25, 0.0, 0.0, 0.0, 0.0, 3.0])
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-12)


def test_task_pd_orientation_error_drives_angular_rows():
    R_d = rot([0.0, 0.3, 0.0])
    R = rot([0.0, 0.0, 0.1]) @ R_d  # a 0.1 rad turn about world z away from R_d
    kp = np.array([20.0, 20.0, 20.0, 1.0, 1.0, 1.0])
    p = TaskPD(R_d, np.zeros(3), kp, np.zeros(6))
    tau, dx = task_pd(R, np.zeros(3), np.eye(6), np.zeros(6), np.zeros(6), p)
    np.testing.assert_allclose(dx, [0.0, 0.0, 0.1, 0.0, 0.0, 0.0], atol=1e-12)
    # J = I: tau = -K_p dx, a restoring torque of 20 * 0.1 = 2 N m about -z
    np.testing.assert_allclose(tau, [0.0, 0.0, -2.0, 0.0, 0.0, 0.0], atol=1e-11)


# ---- hybrid (3.10) -------------------------------------------------------------------


def test_hybrid_matches_hand_computed_torque():
    joint = JointPD(np.zeros(6), np.full(6, 10.0), np.full(6, 1.0))
    x1_d = np.array([0.2, 0.0, 0.4])
    p = Hybrid(joint, x1_d, kp1=np.array([1000.0, 0.0, 500.0]), kv1=np.array([50.0, 0.0, 0.0]))
    q = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    dq = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    k = np.array([0.0, 9.0, 0.0, 0.0, 0.0, 0.0])
    x1 = x1_d + np.array([0.002, 0.5, -0.004])  # y error has zero gain
    J1 = np.array([
        [1.0, 0.2, 0.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 2.0, 0.0, 0.0, 0.0],
    ])
    tau, err = hybrid(q, dq, k, x1, J1, p)
    # joint part: -10 q - 1 dq + k = [-1, -1 + 9, 0, 0, 0, 0]
    # x1' = J1 dq = [0.2, 1, 0]; K_p1 dx1 + K_v1 x1' = [2 + 10, 0, -2] = [12, 0, -2]
    # J1^T [12, 0, -2] = [12, 2.4, -4, 0, 0, 0]
    expected = np.array([-1.0 - 12.0, 8.0 - 2.4, 4.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(err, [0.1, 0, 0, 0, 0, 0, 0.002, 0.5, -0.004], atol=1e-15)


def test_hybrid_with_zero_kp1_kv1_is_joint_pd():
    joint = JointPD(Q_D, KP, KV)
    p = Hybrid(joint, np.array([1.0, 2.0, 3.0]), np.zeros(3), np.zeros(3))
    q = Q_D + 0.05
    dq = np.linspace(-1.0, 1.0, 6)
    k = np.arange(6.0)
    J1 = np.arange(18.0).reshape(3, 6)
    tau_h, _ = hybrid(q, dq, k, np.zeros(3), J1, p)
    tau_j, _ = joint_pd(q, dq, k, joint)
    np.testing.assert_allclose(tau_h, tau_j, atol=1e-12)


# ---- rotation_error ------------------------------------------------------------------

R_D_CASES = [np.eye(3), rot([0.3, -0.2, 0.9]), rot([2.0, 1.0, -1.5])]
AXIS = np.array([1.0, 2.0, -0.5]) / math.sqrt(1.0 + 4.0 + 0.25)


@pytest.mark.parametrize("R_d", R_D_CASES)
def test_rotation_error_is_zero_at_the_set_orientation(R_d):
    np.testing.assert_allclose(rotation_error(R_d.copy(), R_d), np.zeros(3), atol=1e-12)


@pytest.mark.parametrize("R_d", R_D_CASES)
@pytest.mark.parametrize("angle", [1e-4, 0.01, 0.5, 1.5, 3.0, math.pi - 1e-6])
def test_rotation_error_is_the_world_rotation_vector_from_r_d_to_r(R_d, angle):
    w = angle * AXIS
    R = rot(w) @ R_d  # world-frame rotation by w applied after R_d
    np.testing.assert_allclose(rotation_error(R, R_d), w, rtol=0, atol=1e-9)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, -1, 0], [1, 2, 2]])
def test_rotation_error_at_exactly_pi_is_pi_about_the_axis_up_to_sign(axis):
    n = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    R_d = rot([0.3, -0.2, 0.9])
    e = rotation_error(rot(math.pi * n) @ R_d, R_d)
    # a half turn about n equals one about -n: either sign is the right vector
    assert min(np.linalg.norm(e - math.pi * n), np.linalg.norm(e + math.pi * n)) < 1e-7


def test_rotation_error_just_below_pi_keeps_its_direction():
    R_d = rot([2.0, 1.0, -1.5])
    angle = math.pi - 1e-9
    e = rotation_error(rot(angle * AXIS) @ R_d, R_d)
    np.testing.assert_allclose(e, angle * AXIS, atol=1e-6)


@pytest.mark.parametrize("R_d", R_D_CASES)
def test_rotation_error_rate_is_the_angular_velocity(R_d):
    """R(t) = exp(t [w]) R_d has world angular velocity w; d/dt rotation_error = w."""
    w = np.array([0.7, -1.2, 0.4])
    h = 1e-4
    e_plus = rotation_error(rot(h * w) @ R_d, R_d)
    e_minus = rotation_error(rot(-h * w) @ R_d, R_d)
    np.testing.assert_allclose((e_plus - e_minus) / (2 * h), w, rtol=1e-7)


def test_rotation_error_rate_away_from_zero_follows_bch():
    """Near a non-zero error e, a step dR = [w] R dt changes e by (w - e x w / 2) dt.

    (Baker-Campbell-Hausdorff: log(exp(w dt) exp(e)) = e + w dt + [w dt, e] / 2 + ...;
    the next term is O(|e|^2 / 12).)
    """
    R_d = rot([0.3, -0.2, 0.9])
    e0 = np.array([0.01, 0.02, -0.015])
    R0 = rot(e0) @ R_d
    np.testing.assert_allclose(rotation_error(R0, R_d), e0, atol=1e-12)
    w = np.array([0.0, 0.0, 1.0])
    dt = 1e-5
    de = rotation_error(rot(dt * w) @ R0, R_d) - rotation_error(rot(-dt * w) @ R0, R_d)
    np.testing.assert_allclose(de / (2 * dt), w - 0.5 * np.cross(e0, w), atol=1e-4)


def test_rotation_error_keeps_precision_for_tiny_rotations():
    for angle in (1e-8, 1e-9):
        e = rotation_error(rot(angle * AXIS), np.eye(3))
        np.testing.assert_allclose(e, angle * AXIS, rtol=1e-6)


# ---- parameter validation ------------------------------------------------------------


def _raises_naming(field: str, fn, *args):
    with pytest.raises(ConfigError) as info:
        fn(*args)
    assert info.value.key == field
    assert field in str(info.value)


@pytest.mark.parametrize(
    ("field", "args"),
    [
        ("controller.kp", (Q_D, -KP, KV)),
        ("controller.kp", (Q_D, np.zeros(6), KV)),  # K_p must be positive definite
        ("controller.kv", (Q_D, KP, np.r_[KV[:5], -1.0])),
        ("controller.kp", (Q_D, KP[:5], KV)),
        ("controller.kv", (Q_D, KP, np.r_[KV, 1.0])),
        ("controller.q_d", (Q_D[:3], KP, KV)),
        ("controller.q_d", (np.r_[Q_D[:5], np.nan], KP, KV)),
        ("controller.kp", (Q_D, np.r_[KP[:5], np.inf], KV)),
        ("controller.kv", (Q_D, KP, np.r_[np.nan, KV[1:]])),
    ],
)
def test_joint_pd_params_are_validated(field, args):
    _raises_naming(field, JointPD, *args)


KPT = np.array([80.0, 80.0, 80.0, 3000.0, 3000.0, 3000.0])
KVT = np.array([0.4, 0.4, 0.4, 200.0, 200.0, 200.0])


@pytest.mark.parametrize(
    ("field", "args"),
    [
        ("controller.kp_task", (np.eye(3), np.zeros(3), np.r_[-1.0, KPT[1:]], KVT)),
        ("controller.kp_task", (np.eye(3), np.zeros(3), np.r_[0.0, KPT[1:]], KVT)),
        ("controller.kv_task", (np.eye(3), np.zeros(3), KPT, -KVT)),
        ("controller.kp_task", (np.eye(3), np.zeros(3), KPT[3:], KVT)),
        ("controller.x_d", (np.eye(3), np.zeros(6), KPT, KVT)),
        ("controller.x_d", (np.eye(3), np.array([0.0, np.inf, 0.0]), KPT, KVT)),
        ("controller.kv_task", (np.eye(3), np.zeros(3), KPT, np.r_[KVT[:5], np.nan])),
    ],
)
def test_task_pd_params_are_validated(field, args):
    _raises_naming(field, TaskPD, *args)


@pytest.mark.parametrize("R_d", [np.eye(2), np.full((3, 3), np.nan)])
def test_task_pd_validates_r_d(R_d):
    with pytest.raises(ConfigError, match="R_d"):
        TaskPD(R_d, np.zeros(3), KPT, KVT)


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("controller.kp1", {"kp1": np.array([-1.0, 0.0, 0.0])}),
        ("controller.kv1", {"kv1": np.array([0.0, -5.0, 0.0])}),
        ("controller.kp1", {"kp1": np.zeros(6)}),
        ("controller.kv1", {"kv1": np.array([np.nan, 0.0, 0.0])}),
        ("controller.x1_d", {"x1_d": np.zeros(2)}),
        ("controller.x1_d", {"x1_d": np.array([0.0, 0.0, np.inf])}),
    ],
)
def test_hybrid_params_are_validated(field, kwargs):
    base = {"joint": JointPD(Q_D, KP, KV), "x1_d": np.zeros(3), "kp1": np.zeros(3),
            "kv1": np.zeros(3)}
    base.update(kwargs)
    with pytest.raises(ConfigError) as info:
        Hybrid(**base)
    assert info.value.key == field
    assert field in str(info.value)


def test_valid_params_are_stored_as_float_arrays():
    p = JointPD([0, 0, 0, 0, 0, 0], [1, 2, 3, 4, 5, 6], [0, 0, 0, 0, 0, 0])
    assert p.kp.dtype == np.float64 and p.kp.shape == (6,)
    np.testing.assert_array_equal(p.kp, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])


def test_null_space_damping_damps_the_self_motion_and_gives_the_task_no_force():
    from forcerig.controller.section3.laws import null_space_damping

    rng = np.random.default_rng(3)
    J = rng.normal(size=(6, 7))  # a redundant arm's Jacobian, full rank
    z = np.linalg.svd(J)[2][-1]  # its null space: J z = 0
    assert np.allclose(J @ z, 0, atol=1e-12)
    # a pure self-motion is damped as a whole; a task-space motion is not touched
    np.testing.assert_allclose(null_space_damping(J, 0.3 * z, 2.0), -0.6 * z, atol=1e-9)
    dq = rng.normal(size=7)
    tau = null_space_damping(J, dq, 2.0)
    # the torque is in the null space: J^+T tau, the task force it makes, is zero
    np.testing.assert_allclose(np.linalg.pinv(J).T @ tau, 0, atol=1e-9)
    np.testing.assert_allclose(null_space_damping(J, J.T @ rng.normal(size=6), 2.0), 0,
                               atol=1e-9)
