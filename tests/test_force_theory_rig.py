"""The Section V theory as the rig applies it to its scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from forcerig.controller.runner import controller_model
from forcerig.controller.section5 import theory as tf
from forcerig.rig import scenario
from forcerig.rig.judging.contact_theory import (
    _arm_step_matrix,
    arm_radius,
    arm_threshold,
    contact_pd_steady_state,
    force_loop,
    force_prediction,
)
from forcerig.rig.judging.contact_theory import gains as rig_gains


def test_effective_mass_is_the_inverse_of_n_j_m_inv_j_t_n_less_the_tool() -> None:
    s = scenario.load("V-2")
    m = controller_model(s)
    q = np.asarray(s.controller.q_d)
    J = m.point_jacobian(q, "tip")[3:, :]
    n = np.array([0, 0, -1.0])
    m_eff = 1 / (n @ J @ np.linalg.solve(m.mass_matrix(q), J.T) @ n)
    loop = force_loop(s)
    assert loop.m_eff == pytest.approx(m_eff - s.plant.tool_mass)
    assert loop.M_E == pytest.approx(s.environment.m_e + s.plant.tool_mass)


def test_whole_arm_and_1d_models_agree_where_the_coupling_is_weak() -> None:
    # D_des threshold on the blackboard: the 1-D loop and the six-joint one within 10%
    s = scenario.load("V-2")
    p = force_prediction(s)
    assert p["min stable D_des, sampled-data, N s/m"] == pytest.approx(
        p["min stable D_des, 1-D sampled, N s/m"], rel=0.10)
    th = p["min stable D_des, sampled-data, N s/m"]
    assert arm_radius(s, 1.05 * th) < 1 < arm_radius(s, 0.95 * th)


def test_direct_feedback_growth_and_integral_bound_on_the_table() -> None:
    s = scenario.variant(scenario.load("V-5"), "kf_1.5")
    p = force_prediction(s)
    assert p["growth per sample (5.20)"] == pytest.approx(1.5 ** 0.5)
    assert not p["stable (sampled-data)"]
    s6 = scenario.variant(scenario.load("V-6"), "stiff_small_kf")
    kmax = arm_threshold(s6, 0.5, 200.0, stable_above=False)
    assert arm_radius(s6, 0.9 * kmax) < 1 < arm_radius(s6, 1.1 * kmax)
    # the 1-D loop of (5.23) gives a lower bound here: the coupling adds damping
    loop = force_loop(s6)
    assert tf.max_stable_kf_integral(loop.m_eff, loop.M_E, loop.D_E, loop.K_E) < kmax


def test_contact_pd_steady_state_balances_5_5() -> None:
    s = scenario.load("V-1")
    p = contact_pd_steady_state(s)
    m = controller_model(s)
    th = np.asarray(p["theta_ss (5.5)"])
    J = m.point_jacobian(th, "tip")[3:, :]
    lhs = np.asarray(s.controller.kp) * (th - np.asarray(s.controller.q_d))
    rhs = J.T @ (p["contact force (5.4), N"] * np.array([0, 0, 1.0]))
    assert np.allclose(lhs, rhs, atol=1e-8)
    assert p["contact force (5.4), N"] == pytest.approx(
        s.environment.k_e * p["surface displacement, m"])
    assert 0 < p["surface displacement, m"] < 0.01


@pytest.mark.parametrize("row, variant, law", [("V-5", "kf_0.5", "direct_force"),
                                               ("V-6", "stiff_small_kf", "integral_force"),
                                               ("V-2", None, "impedance_force")])
def test_a_wrong_law_in_the_controller_leaves_both_theories_the_papers(
        row: str, variant: str | None, law: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # the theories write the paper's laws themselves (section5.theory.paper_force): a
    # controller's law that pushes twice as hard must not move the 1-D or the whole-arm
    # prediction with it (then its measurement disagrees), and the paper's own law does
    from forcerig.controller.section5 import laws as laws5

    s = scenario.load(row)
    s = scenario.variant(s, variant) if variant else s
    loop, g = force_loop(s), rig_gains(s)

    def predicted() -> tuple[np.ndarray, np.ndarray]:
        # the closed-loop poles (the whole spectrum: the largest may be a position mode)
        return (np.sort_complex(tf.sampled_poles(loop, g, s.run.dt)),
                np.sort_complex(np.linalg.eigvals(_arm_step_matrix(s))))

    def doubling(real):  # type: ignore[no-untyped-def]
        def doubled(*args, **kw):  # type: ignore[no-untyped-def]
            out = real(*args, **kw)
            return (out[0], 2.0 * out[1]) if isinstance(out, tuple) else 2.0 * out
        return doubled

    before = predicted()
    with monkeypatch.context() as m:
        m.setattr(laws5, law, doubling(getattr(laws5, law)))
        m.setattr(laws5, "normal_force", doubling(laws5.normal_force))
        unmoved = predicted()
    np.testing.assert_array_equal(unmoved[0], before[0])
    np.testing.assert_array_equal(unmoved[1], before[1])
    monkeypatch.setattr(tf, "paper_force", doubling(tf.paper_force))
    after = predicted()
    assert not np.allclose(after[0], before[0], rtol=1e-6)
    assert not np.allclose(after[1], before[1], rtol=1e-6)
