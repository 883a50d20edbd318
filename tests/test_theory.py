"""The Section III predictions of ``controller.section3.theory`` against independent values.

The steady states are checked by their defining equations ((3.5), (3.9b), the law's
static balance) evaluated here with the model's own Jacobian and FK; the linearisation
against the gains it must return for joint PD; the pole functions against the roots of
m s^2 + d s + k and the eigenvalues of the semi-implicit Euler map worked out by hand
for decoupled (diagonal) systems.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from forcerig.controller.lawbook.paper import build_law
from forcerig.controller.runner import controller_model
from forcerig.controller.section3 import theory
from forcerig.rig.scenario import from_dict

Q_D = np.array([0.0, 0.6, 2.6, 0.0, 0.6, 0.0])
Q_D_TASK = np.array([0.0, 0.6, 2.6, 0.0, 1.2, 0.0])
F_TIP = np.array([15.0, 10.0, -30.0])


@pytest.fixture(scope="module")
def joint_case():
    scen = from_dict({"controller": {"law": "joint_pd", "q_d": Q_D.tolist()}})
    model = controller_model(scen)
    return scen, model, build_law(scen, model)


@pytest.fixture(scope="module")
def task_case():
    scen = from_dict({"controller": {"law": "task_pd", "q_d": Q_D_TASK.tolist()}})
    model = controller_model(scen)
    return scen, model, build_law(scen, model)


def _assert_same_roots(got, expected, tol):
    """Every expected root matched one-to-one by a computed root within ``tol``."""
    got = list(np.asarray(got, dtype=complex))
    assert len(got) == len(expected)
    for r in expected:
        i = int(np.argmin([abs(g - r) for g in got]))
        assert abs(got[i] - r) < tol * max(1.0, abs(r)), (r, got)
        got.pop(i)


# ---- steady states -------------------------------------------------------------------


def test_theta_ss_joint_pd_solves_3_5(joint_case):
    scen, model, _ = joint_case
    kp = np.asarray(scen.controller.kp)
    q = theory.theta_ss_joint_pd(model, Q_D, kp, F_TIP, "tip")
    f = -F_TIP  # the force the arm exerts
    J = model.point_jacobian(q, "tip")[3:, :]
    residual = kp * (q - Q_D) + J.T @ f  # (3.5)
    assert np.max(np.abs(residual)) < 1e-8
    assert np.linalg.norm(q - Q_D) > 1e-2  # a real deflection, not the trivial point


def test_theta_ss_joint_pd_tends_to_linear_3_9a_quadratically(joint_case):
    scen, model, _ = joint_case
    kp = np.asarray(scen.controller.kp)
    J_d = model.point_jacobian(Q_D, "tip")[3:, :]
    errs = []
    for s in (0.1, 0.05, 0.025):
        F = s * F_TIP
        q_ss = theory.theta_ss_joint_pd(model, Q_D, kp, F, "tip")
        q_lin = Q_D + (J_d.T @ F) / kp  # (3.9a) with J at theta_d, f = -F
        np.testing.assert_allclose(theory.theta_ss_linear(model, Q_D, kp, F, "tip"), q_lin,
                                   atol=1e-14)
        errs.append(np.linalg.norm(q_ss - q_lin))
        # the first-order part is proportional to the force
        assert np.linalg.norm(q_lin - Q_D) == pytest.approx(s * np.linalg.norm(
            (J_d.T @ F_TIP) / kp), rel=1e-12)
    # halving the force quarters the gap between (3.5) and its linearisation
    for a, b in itertools.pairwise(errs):
        assert a / b == pytest.approx(4.0, rel=0.05)


def test_dx_ss_task_pd_is_force_over_linear_gain():
    kp_task = np.array([80.0, 80.0, 80.0, 3000.0, 1500.0, 6000.0])
    F = np.array([15.0, -10.0, 30.0])
    np.testing.assert_allclose(theory.dx_ss_task_pd(kp_task, F), [0.005, -1 / 150, 0.005],
                               rtol=1e-14)


def test_theta_ss_law_task_pd_gives_3_9b_tip_displacement(task_case):
    scen, model, law = task_case
    q_ss = theory.theta_ss_law(model, law, Q_D_TASK, F_TIP, "tip")
    R_d, x_d = model.tip_pose(Q_D_TASK)
    R, x = model.tip_pose(q_ss)
    kp_lin = np.asarray(scen.controller.kp_task)[3:]
    # (3.9b): x_ss - x_d = -K_p^-1 f = K_p^-1 F, whatever the configuration
    np.testing.assert_allclose(x - x_d, F_TIP / kp_lin, atol=1e-9)
    # no moment is applied, so the orientation does not change
    np.testing.assert_allclose(R, R_d, atol=1e-8)


def test_theta_ss_law_joint_pd_agrees_with_theta_ss_joint_pd(joint_case):
    scen, model, law = joint_case
    kp = np.asarray(scen.controller.kp)
    a = theory.theta_ss_law(model, law, Q_D, F_TIP, "tip")
    b = theory.theta_ss_joint_pd(model, Q_D, kp, F_TIP, "tip")
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_theta_ss_law_hybrid_balances_and_stiffens_the_point():
    F = np.array([40.0, 30.0, -60.0])
    disp = []
    for kp1 in (0.0, 5000.0, 20000.0):
        scen = from_dict({"controller": {"law": "hybrid", "point": "elbow", "q_d": Q_D.tolist(),
                                         "kp1": [kp1] * 3, "kv1": [100.0] * 3}})
        model = controller_model(scen)
        q = theory.theta_ss_law(model, build_law(scen, model), Q_D, F, "elbow")
        J1 = model.point_jacobian(q, "elbow")[3:, :]
        dx1 = model.point_position(q, "elbow") - model.point_position(Q_D, "elbow")
        kp = np.asarray(scen.controller.kp)
        # static (3.10) with the push F on the arm: K_p dq + J1^T K_p1 dx1 = J1^T F
        residual = kp * (q - Q_D) + J1.T @ (kp1 * dx1) - J1.T @ F
        assert np.max(np.abs(residual)) < 1e-7
        disp.append(np.linalg.norm(dx1))
    assert disp[0] > disp[1] > disp[2] > 0.0


# ---- linearisation and poles ---------------------------------------------------------


def test_linearise_joint_pd_without_force_returns_the_gains(joint_case):
    scen, model, law = joint_case
    M, D, K = theory.linearise(model, law, Q_D, np.zeros(3), "tip")
    np.testing.assert_allclose(K, np.diag(scen.controller.kp), rtol=0, atol=1e-5)
    np.testing.assert_allclose(D, np.diag(scen.controller.kv), rtol=0, atol=1e-5)
    np.testing.assert_array_equal(M, model.mass_matrix(Q_D))


def _task_linearisation(kp_task):
    scen = from_dict({"controller": {"law": "task_pd", "q_d": Q_D_TASK.tolist(),
                                     "kp_task": kp_task}})
    model = controller_model(scen)
    _, D, K = theory.linearise(model, build_law(scen, model), Q_D_TASK, np.zeros(3), "tip")
    J = model.point_jacobian(Q_D_TASK, "tip")
    return scen, J, D, K


def test_linearise_task_pd_translational_stiffness_is_jt_kp_j():
    """Without force, d/dq of -J^T K_p dx at x = x_d is J^T K_p J (dx' = J q').

    Rotational gains are ~0 here, so rotation_error plays no part (see the next test).
    """
    scen, J, D, K = _task_linearisation([1e-9, 1e-9, 1e-9, 3000.0, 2000.0, 1000.0])
    kp = np.asarray(scen.controller.kp_task)
    kv = np.asarray(scen.controller.kv_task)
    E = J.T @ np.diag(kp) @ J
    np.testing.assert_allclose(K, E, rtol=0, atol=1e-6 * np.abs(E).max())
    np.testing.assert_allclose(D, J.T @ np.diag(kv) @ J, rtol=0, atol=1e-6)


def test_linearise_task_pd_full_stiffness_is_jt_kp_j():
    scen, J, _, K = _task_linearisation([80.0, 80.0, 80.0, 3000.0, 3000.0, 3000.0])
    E = J.T @ np.diag(scen.controller.kp_task) @ J
    np.testing.assert_allclose(K, E, rtol=0, atol=1e-6 * np.abs(E).max())


M_DIAG = np.array([2.0, 1.0, 0.5, 0.1, 0.05, 0.02])
D_DIAG = np.array([80.0, 2.0, 1.0, 0.6, 0.5, 0.15])
K_DIAG = np.array([400.0, 400.0, 200.0, 20.0, 20.0, 10.0])


def _continuous_roots(m, d, k):
    disc = complex(d * d - 4 * m * k)
    sq = disc ** 0.5
    return [(-d + sq) / (2 * m), (-d - sq) / (2 * m)]


def test_closed_loop_poles_of_a_diagonal_system_are_the_axis_roots():
    expected = [r for m, d, k in zip(M_DIAG, D_DIAG, K_DIAG, strict=True)
                for r in _continuous_roots(m, d, k)]
    # the set mixes over-damped (axis 0) and under-damped axes
    assert any(abs(r.imag) > 0 for r in expected) and any(r.imag == 0 for r in expected)
    poles = theory.closed_loop_poles(np.diag(M_DIAG), np.diag(D_DIAG), np.diag(K_DIAG))
    _assert_same_roots(poles, expected, 1e-9)


def test_closed_loop_poles_of_the_arm_solve_the_quadratic_eigenproblem(joint_case):
    _, model, law = joint_case
    M, D, K = theory.linearise(model, law, Q_D, F_TIP, "tip")
    poles = theory.closed_loop_poles(M, D, K)
    assert len(poles) == 12
    for s in poles:
        P = M * s * s + D * s + K
        sv = np.linalg.svd(P, compute_uv=False)
        assert sv[-1] / sv[0] < 1e-9
    assert np.all(poles.real < 0)  # the default gains are stable in continuous time


def _euler_roots(m, c, k, dt):
    """Eigenvalues of v+ = v + dt (-k q - c v) / m, q+ = q + dt v+ (hand-derived).

    The map is [[1 - dt^2 k/m, dt (1 - dt c/m)], [-dt k/m, 1 - dt c/m]]: its trace is
    2 - dt^2 k/m - dt c/m and its determinant 1 - dt c/m.
    """
    tr = 2.0 - dt * dt * k / m - dt * c / m
    det = 1.0 - dt * c / m
    sq = complex(tr * tr - 4 * det) ** 0.5
    return [(tr + sq) / 2, (tr - sq) / 2]


def test_sampled_poles_without_delay_match_the_hand_euler_map():
    dt = 0.001
    poles = theory.sampled_poles(np.diag(M_DIAG), np.diag(D_DIAG), np.diag(K_DIAG), dt, 0)
    expected = [r for m, c, k in zip(M_DIAG, D_DIAG, K_DIAG, strict=True)
                for r in _euler_roots(m, c, k, dt)]
    _assert_same_roots(poles, expected, 1e-9)


def test_sampled_poles_with_one_sample_delay_match_the_hand_map():
    """delay 1: u+ = -k q - c v, v+ = v + dt u / m, q+ = q + dt v+ (state [q, v, u])."""
    dt = 0.001
    poles = theory.sampled_poles(np.diag(M_DIAG), np.diag(D_DIAG), np.diag(K_DIAG), dt, 1)
    expected = []
    for m, c, k in zip(M_DIAG, D_DIAG, K_DIAG, strict=True):
        A = np.array([[1.0, dt, dt * dt / m],
                      [0.0, 1.0, dt / m],
                      [-k, -c, 0.0]])
        expected.extend(np.linalg.eigvals(A))
    _assert_same_roots(poles, expected, 1e-9)


def test_sampled_poles_size_grows_with_delay():
    M, D, K = np.diag(M_DIAG), np.diag(D_DIAG), np.diag(K_DIAG)
    for delay in (0, 1, 2, 3):
        assert len(theory.sampled_poles(M, D, K, 0.001, delay)) == 6 * (2 + delay)


def test_sampled_poles_tend_to_exp_of_continuous_poles_for_small_dt():
    dt = 1e-5
    M, D, K = np.diag(M_DIAG), np.diag(D_DIAG), np.diag(K_DIAG)
    s = theory.closed_loop_poles(M, D, K)
    z = theory.sampled_poles(M, D, K, dt, 0)
    # semi-implicit Euler is first order: z = exp(s dt) + O((s dt)^2)
    _assert_same_roots(z, list(np.exp(s * dt)), 1e-3)


def test_sampled_poles_unstable_for_large_explicit_damping():
    m, dt = 0.02, 0.001
    c = 2.5 * m / dt  # c dt / m = 2.5 > 2
    M, D, K = np.eye(6) * m, np.eye(6) * c, np.eye(6) * 1.0
    z = theory.sampled_poles(M, D, K, dt, 0)
    assert np.max(np.abs(z)) > 1.0
    # determinant of each axis map is 1 - c dt / m = -1.5: one root beyond -1
    assert np.min(z.real) < -1.0


def test_sampled_poles_stable_for_small_gains():
    M, D, K = np.diag(M_DIAG), np.diag(D_DIAG) * 0.1, np.diag(K_DIAG) * 0.1
    for delay in (0, 1, 2):
        assert np.max(np.abs(theory.sampled_poles(M, D, K, 0.001, delay))) < 1.0


# ---- (3.11) bound for a sinusoid -----------------------------------------------------


def test_sinusoid_bound_quasi_static_is_the_static_displacement(joint_case):
    scen, model, law = joint_case
    F_amp = np.array([0.0, 0.0, -10.0])
    bound = theory.sinusoid_bound(model, law, Q_D, np.zeros(3), F_amp, 1e-3, "tip")
    J = model.point_jacobian(Q_D, "tip")[3:, :]
    static = np.linalg.norm(J @ ((J.T @ F_amp) / np.asarray(scen.controller.kp)))
    assert bound == pytest.approx(static, rel=0.01)


def test_sinusoid_bound_is_proportional_to_the_amplitude(joint_case):
    _, model, law = joint_case
    F_amp = np.array([3.0, -2.0, -10.0])
    b1 = theory.sinusoid_bound(model, law, Q_D, np.zeros(3), F_amp, 2.0, "tip")
    b2 = theory.sinusoid_bound(model, law, Q_D, np.zeros(3), 2 * F_amp, 2.0, "tip")
    assert b1 > 0.0
    assert b2 == pytest.approx(2 * b1, rel=1e-6)


def test_sinusoid_bound_high_frequency_is_mass_limited(joint_case):
    """Far above resonance the response is |J M^-1 J^T F| / w^2."""
    _, model, law = joint_case
    F_amp = np.array([0.0, 0.0, -10.0])
    f = 2000.0
    bound = theory.sinusoid_bound(model, law, Q_D, np.zeros(3), F_amp, f, "tip")
    J = model.point_jacobian(Q_D, "tip")[3:, :]
    w = 2 * math.pi * f
    inertial = np.linalg.norm(J @ np.linalg.solve(model.mass_matrix(Q_D), J.T @ F_amp)) / w**2
    assert bound == pytest.approx(inertial, rel=0.01)


def test_a_redundant_arms_neutral_self_motion_is_not_counted_and_nothing_else_is_dropped():
    poles = np.array([0.5, 1.0 + 1e-9, 0.9 + 0.3j, 1.0000001])
    assert theory.without_self_motion(poles, 0) is poles  # six joints or fewer: all of them
    np.testing.assert_array_equal(theory.without_self_motion(poles, 1),
                                  [0.5, 0.9 + 0.3j, 1.0000001])
    unstable = np.array([0.5, 1.2])  # not a neutral pole: it stays, and says unstable
    np.testing.assert_array_equal(theory.without_self_motion(unstable, 1), unstable)
