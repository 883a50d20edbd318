"""``controller.section5.theory`` against independent computations.

Routh-Hurwitz against ``numpy.roots``; the closed-form thresholds against the roots of
the polynomial just above and below them; the sampled model against a time-domain
simulation of the rig's difference equations written out here (with f_des != 0, a
history list for the delay, no matrices) and against the closed forms of the 1-D
rigid loops (z^(d+1) = K_F, z^d (z - 1) + K_F dt = 0); and the sampled thresholds as
dt -> 0 against the continuous ones.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from forcerig.controller.section5 import theory as tf
from forcerig.errors import ConfigError

# the V-3 style numbers of the brief
KP, KV, M_EFF, M_E, D_E = 3000.0, 200.0, 5.0, 0.5, 20.0


def loop(K_E: float) -> tf.ForceLoop:
    return tf.ForceLoop(M_EFF, M_E, D_E, K_E)


def hurwitz_by_roots(coeffs) -> bool:
    return bool(np.all(np.roots(coeffs).real < 0))


# ---- Routh-Hurwitz ----------------------------------------------------------------


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5, 6])
def test_routh_hurwitz_matches_roots_on_random_polynomials(degree):
    rng = np.random.default_rng(degree)
    checked = {True: 0, False: 0}
    for _ in range(400):
        # random roots, real or in conjugate pairs, with |Re| well away from 0
        roots: list[complex] = []
        while len(roots) < degree:
            re = rng.choice([-1.0, 1.0], p=[0.7, 0.3]) * rng.uniform(0.1, 3.0)
            if degree - len(roots) >= 2 and rng.random() < 0.5:
                im = rng.uniform(0.1, 5.0)
                roots += [complex(re, im), complex(re, -im)]
            else:
                roots.append(complex(re, 0.0))
        coeffs = rng.uniform(0.2, 5.0) * np.real(np.poly(roots))
        expected = all(r.real < 0 for r in roots)
        assert tf.routh_hurwitz(coeffs) is expected, (roots, coeffs)
        assert tf.routh_hurwitz(-coeffs) is expected  # sign of the whole polynomial
        checked[expected] += 1
    assert min(checked.values()) > 20  # both verdicts exercised


def test_routh_hurwitz_on_random_coefficients_of_cubics():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        a = rng.uniform(0.01, 10.0, size=4)
        if abs(np.max(np.roots(a).real)) < 1e-6:
            continue
        assert tf.routh_hurwitz(a) is hurwitz_by_roots(a), a


def test_routh_hurwitz_degenerate_cases_are_not_stable():
    assert not tf.routh_hurwitz([1.0, 0.0, 1.0])  # s^2 + 1: roots on the axis
    assert not tf.routh_hurwitz([1.0, 1.0, 1.0, 1.0])  # (s + 1)(s^2 + 1): a2 a1 = a3 a0
    assert not tf.routh_hurwitz([1.0, 2.0, 2.0, 4.0, 1.0])  # zero in the first column
    assert not tf.routh_hurwitz([0.0, 1.0, 1.0])  # zero leading coefficient
    assert not tf.routh_hurwitz([1.0, 3.0, 0.0])  # a root at 0
    assert tf.routh_hurwitz([2.0])  # a constant has no roots
    assert tf.routh_hurwitz([1.0, 2.0])
    with pytest.raises(ConfigError):
        tf.routh_hurwitz([])


# ---- continuous-time polynomials and thresholds -----------------------------------


def test_impedance_polynomial_is_the_linear_ode_of_the_loop():
    """Eigenvalues of the first-order system (x, v, x_des) equal the polynomial's roots."""
    lp, g = loop(3e3), tf.ImpedanceGains(KP, KV, 40.0)
    mt = M_EFF + M_E
    # x' = v; m_t v' = F - D_E v - K_E x, F = Kp (x_des - x) - Kv v;
    # x_des' = -f / D_des, f = F - m_eff v'
    Fx, Fv, Fd = -KP, -KV, KP
    ax, av, ad = (Fx - lp.K_E) / mt, (Fv - lp.D_E) / mt, Fd / mt
    fx, fv, fd = Fx - M_EFF * ax, Fv - M_EFF * av, Fd - M_EFF * ad
    A = np.array([[0, 1, 0], [ax, av, ad], [-fx / g.D_des, -fv / g.D_des, -fd / g.D_des]])
    got = np.sort_complex(np.roots(tf.char_poly_impedance(lp, g)))
    assert np.allclose(got, np.sort_complex(np.linalg.eigvals(A)), rtol=1e-9)


def test_integral_polynomial_is_the_linear_ode_of_the_loop():
    lp, g = loop(3e4), tf.IntegralGains(2.5)
    mt = M_EFF + M_E
    # x' = v; m_t v' = F - D_E v - K_E x; F = -K_F I, I' = f = F - m_eff v'
    ax, av, aI = -lp.K_E / mt, -lp.D_E / mt, -g.K_F / mt
    A = np.array([[0, 1, 0], [ax, av, aI],
                  [-M_EFF * ax, -M_EFF * av, -g.K_F - M_EFF * aI]])
    got = np.sort_complex(np.roots(tf.char_poly_integral(lp, g)))
    assert np.allclose(got, np.sort_complex(np.linalg.eigvals(A)), rtol=1e-9)


def test_rigid_polynomials_are_first_order():
    assert np.allclose(tf.char_poly_impedance(loop(math.inf), tf.ImpedanceGains(KP, KV, 30.0)),
                       [1.0, 100.0])
    assert np.allclose(tf.char_poly_integral(loop(math.inf), tf.IntegralGains(7.0)), [1.0, 7.0])


@pytest.mark.parametrize("K_E", [3e3, 5e3, 1e4, 1e5, 1e6, 1e8])
def test_min_stable_d_des_separates_stable_from_unstable(K_E):
    D = tf.min_stable_d_des(M_EFF, M_E, D_E, K_E, KP, KV)
    assert 0 < D < math.inf
    for factor, stable in [(1.001, True), (1.5, True), (100.0, True), (0.999, False),
                           (0.7, False)]:
        poly = tf.char_poly_impedance(loop(K_E), tf.ImpedanceGains(KP, KV, D * factor))
        assert hurwitz_by_roots(poly) is stable, (K_E, factor)
        assert tf.routh_hurwitz(poly) is stable


def test_min_stable_d_des_on_random_parameters():
    rng = np.random.default_rng(3)
    found = 0
    for _ in range(300):
        m, ME, DE = rng.uniform(0.5, 20), rng.uniform(0, 5), rng.uniform(0, 200)
        KE, Kp, Kv = 10 ** rng.uniform(2, 7), 10 ** rng.uniform(2, 4), rng.uniform(1, 300)
        D = tf.min_stable_d_des(m, ME, DE, KE, Kp, Kv)
        lp = tf.ForceLoop(m, ME, DE, KE)
        if D == 0.0:  # claimed stable for every D_des > 0 (down to the window, if any)
            for Dd in np.geomspace(1e-2, 1e6, 30):
                assert hurwitz_by_roots(tf.char_poly_impedance(lp, tf.ImpedanceGains(Kp, Kv, Dd)))
            continue
        found += 1
        above = tf.char_poly_impedance(lp, tf.ImpedanceGains(Kp, Kv, D * 1.001))
        below = tf.char_poly_impedance(lp, tf.ImpedanceGains(Kp, Kv, D * 0.999))
        assert hurwitz_by_roots(above) and not hurwitz_by_roots(below)
    assert found > 100


def test_min_stable_d_des_grows_with_stiffness_and_saturates():
    Ds = [tf.min_stable_d_des(M_EFF, M_E, D_E, K, KP, KV) for K in np.geomspace(2e3, 1e9, 30)]
    assert np.all(np.diff(Ds) > 0)
    assert Ds[-1] == pytest.approx(KP * M_EFF / (D_E + KV), rel=1e-3)
    assert tf.min_stable_d_des(M_EFF, M_E, D_E, math.inf, KP, KV) == 0.0


def test_max_stable_kf_integral_separates_and_shrinks_with_stiffness():
    Ks = np.geomspace(1e3, 1e9, 25)
    bounds = [tf.max_stable_kf_integral(M_EFF, M_E, D_E, K) for K in Ks]
    assert all(math.isfinite(b) for b in bounds)
    assert np.all(np.diff(bounds) < 0)
    assert bounds[-1] == pytest.approx(D_E / M_EFF, rel=1e-3)  # the limit for K_E -> inf
    for K, b in zip(Ks, bounds, strict=True):
        lp = loop(K)
        assert hurwitz_by_roots(tf.char_poly_integral(lp, tf.IntegralGains(b * 0.999)))
        assert not hurwitz_by_roots(tf.char_poly_integral(lp, tf.IntegralGains(b * 1.001)))
        for kf in np.geomspace(1e-3 * b, 0.99 * b, 8):  # the whole range below is stable
            assert hurwitz_by_roots(tf.char_poly_integral(lp, tf.IntegralGains(kf)))
    # rigid: any K_F > 0 in continuous time
    assert tf.max_stable_kf_integral(M_EFF, M_E, D_E, math.inf) == math.inf
    assert tf.continuous_stable(loop(math.inf), tf.IntegralGains(1e6))
    # no damping on a finite surface: no K_F > 0 is stable
    assert tf.max_stable_kf_integral(M_EFF, M_E, 0.0, 1e5) == 0.0
    # a very soft surface: no bound
    assert tf.max_stable_kf_integral(M_EFF, M_E, D_E, 50.0) == math.inf


def test_continuous_loop_restabilises_at_huge_gain_but_not_at_the_rigs_rate():
    """The window above the larger root of q (see the docstrings)."""
    lp, K = loop(1e5), 1e6
    assert hurwitz_by_roots(tf.char_poly_integral(lp, tf.IntegralGains(K)))
    assert tf.sampled_radius(lp, tf.IntegralGains(K), 1e-5, 0) < 1.0  # K dt = 10: survives
    assert tf.sampled_radius(lp, tf.IntegralGains(K), 1e-3, 0) > 1.0  # gone at 1 kHz
    assert tf.sampled_radius(lp, tf.IntegralGains(K), 1e-3, 1) > 1.0
    # and the sampled threshold is the first crossing, below the window
    assert tf.sampled_max_kf_integral(lp, 1e-5, 0) < 10.0


def test_direct_feedback_on_a_finite_surface():
    lp = loop(1e4)
    assert tf.continuous_stable(lp, tf.DirectGains(0.5))
    assert not tf.continuous_stable(lp, tf.DirectGains(1.5))
    assert tf.continuous_stable(loop(math.inf), tf.DirectGains(0.9))
    assert not tf.continuous_stable(loop(math.inf), tf.DirectGains(1.1))


# ---- the sampled model against a simulation written here ---------------------------


def simulate(lp: tf.ForceLoop, law: str, gains: dict, dt: float, d: int, n: int,
             f_des: float = 12.0) -> np.ndarray:
    """|f_k - f_des| over n steps of the rig's loop, started off equilibrium."""
    m, ME, DE, KE = lp.m_eff, lp.M_E, lp.D_E, lp.K_E
    rigid = math.isinf(KE)
    x_eq = 0.0 if rigid else f_des / KE
    x, v = x_eq, 0.0
    if not rigid:
        x += 1e-4
        v = 2e-3
    f_meas = f_des + 0.5  # the force of the step before state 0
    x_des = x_eq + f_des / gains.get("Kp", 1.0)  # F = Kp (x_des - x) = f_des at rest
    integral = 0.0  # F = f_des - K_F * 0 = f_des at rest
    commands = [f_des + 0.3 * (i + 1) for i in range(d)]  # computed before state 0
    out = np.empty(n)
    for k in range(n):
        if law == "impedance":
            x_des -= dt * (f_meas - f_des) / gains["D_des"]
            F = gains["Kp"] * (x_des - x) - gains["Kv"] * v
        elif law == "integral":
            integral += dt * (f_meas - f_des)
            F = f_des - gains["K_F"] * integral
        else:
            F = f_des + gains["K_F"] * (f_meas - f_des)
        commands.append(F)
        applied = commands[k]  # computed at state k - d
        if rigid:
            f_meas = applied
        else:
            acc = (applied - DE * v - KE * x) / (m + ME)
            v += dt * acc
            x += dt * v
            f_meas = applied - m * acc
        out[k] = abs(f_meas - f_des)
    return out


def measured_rate(err: np.ndarray, start: int = 1000, span: int = 700, win: int = 300) -> float:
    a = np.max(err[start:start + win])
    b = np.max(err[start + span:start + span + win])
    return float((b / a) ** (1.0 / span))


CASES = [
    ("impedance", 3e3, {"Kp": KP, "Kv": KV, "D_des": 25.0}, 1),
    ("impedance", 3e3, {"Kp": KP, "Kv": KV, "D_des": 14.0}, 1),
    ("impedance", 1e5, {"Kp": KP, "Kv": KV, "D_des": 90.0}, 2),
    ("impedance", 1e5, {"Kp": KP, "Kv": KV, "D_des": 55.0}, 0),
    ("impedance", math.inf, {"Kp": KP, "Kv": KV, "D_des": 3.03}, 1),
    ("impedance", math.inf, {"Kp": KP, "Kv": KV, "D_des": 2.97}, 1),
    ("integral", 3e4, {"K_F": 2.0}, 1),
    ("integral", 3e4, {"K_F": 25.0}, 1),
    ("integral", 1e7, {"K_F": 20.0}, 1),
    ("integral", math.inf, {"K_F": 990.0}, 1),
    ("integral", math.inf, {"K_F": 1010.0}, 1),
    ("integral", math.inf, {"K_F": 430.0}, 3),
    ("direct", 1e4, {"K_F": 0.6}, 1),
    ("direct", 1e4, {"K_F": 1.01}, 2),
]


def make_gains(law: str, g: dict) -> tf.Gains:
    if law == "impedance":
        return tf.ImpedanceGains(g["Kp"], g["Kv"], g["D_des"])
    return tf.IntegralGains(g["K_F"]) if law == "integral" else tf.DirectGains(g["K_F"])


@pytest.mark.parametrize(("law", "K_E", "gains", "d"), CASES)
def test_sampled_radius_matches_simulation(law, K_E, gains, d):
    dt = 1e-3
    rho = tf.sampled_radius(loop(K_E), make_gains(law, gains), dt, d)
    assert 0.99 < rho < 1.01 and abs(rho - 1) > 5e-4, rho  # measurable in 2000 steps
    rate = measured_rate(simulate(loop(K_E), law, gains, dt, d, 2000))
    assert rate == pytest.approx(rho, abs=2e-4)
    assert (rate < 1) is (rho < 1)


@pytest.mark.parametrize("d", [0, 1, 2, 3])
@pytest.mark.parametrize("K_F", [0.8, 0.97, 1.03, 1.2, -0.9])
def test_direct_feedback_growth_on_a_rigid_surface(K_F, d):
    growth = tf.growth_per_sample_direct(K_F, d)
    assert growth == pytest.approx(abs(K_F) ** (1 / (d + 1)))
    rho = tf.sampled_radius(loop(math.inf), tf.DirectGains(K_F), 1e-3, d)
    assert rho == pytest.approx(growth, rel=1e-9)
    err = simulate(loop(math.inf), "direct", {"K_F": K_F}, 1e-3, d, 100)
    # every (d+1)-th sample is multiplied by K_F exactly
    k0 = 5
    assert err[k0 + d + 1] == pytest.approx(abs(K_F) * err[k0], rel=1e-6)
    rate = measured_rate(err, start=k0, span=12 * (d + 1), win=d + 1)
    assert rate == pytest.approx(growth, rel=1e-6)
    assert (growth < 1) is (abs(K_F) < 1)


@pytest.mark.parametrize("d", [0, 1, 2, 3, 5])
def test_integral_on_a_rigid_surface_against_the_1d_closed_form(d):
    dt = 1e-3
    # the characteristic polynomial z^d (z - 1) + K_F dt, by numpy.roots
    for g in [0.05, 0.3, 0.9, 1.5]:
        poly = np.polyadd(np.polymul([1.0, -1.0], [1.0] + [0.0] * d), [g])
        expected = float(np.max(np.abs(np.roots(poly))))
        got = tf.sampled_radius(loop(math.inf), tf.IntegralGains(g / dt), dt, d)
        assert got == pytest.approx(expected, rel=1e-9)
    bound = tf.sampled_max_kf_integral(loop(math.inf), dt, d)
    assert bound == pytest.approx(tf.rigid_integral_max_kf(dt, d), rel=2e-4)
    assert bound * dt == pytest.approx(2 * math.sin(math.pi / (4 * d + 2)), rel=2e-4)
    if d == 1:
        assert bound * dt == pytest.approx(1.0, rel=2e-4)  # z^2 - z + K_F dt: K_F dt < 1
    # the same loop is impedance control (5.14) with K_F = Kp / D_des
    D = tf.sampled_min_d_des(loop(math.inf), KP, KV, dt, d)
    assert D == pytest.approx(KP / tf.rigid_integral_max_kf(dt, d), rel=2e-4)


# ---- sampled thresholds ---------------------------------------------------------


@pytest.mark.parametrize("K_E", [3e3, 1e5])
def test_sampled_thresholds_tend_to_the_continuous_ones(K_E):
    lp = loop(K_E)
    D_c = tf.min_stable_d_des(M_EFF, M_E, D_E, K_E, KP, KV)
    D_s = tf.sampled_min_d_des(lp, KP, KV, 1e-5, 0)
    assert D_s == pytest.approx(D_c, rel=1e-2)
    K_c = tf.max_stable_kf_integral(M_EFF, M_E, D_E, K_E)
    K_s = tf.sampled_max_kf_integral(lp, 1e-5, 0)
    assert K_s == pytest.approx(K_c, rel=1e-2)


def test_sampled_thresholds_are_boundaries_of_the_radius():
    lp, dt = loop(3e3), 1e-3
    D = tf.sampled_min_d_des(lp, KP, KV, dt, 1)
    assert tf.sampled_radius(lp, tf.ImpedanceGains(KP, KV, D * 1.001), dt, 1) < 1
    assert tf.sampled_radius(lp, tf.ImpedanceGains(KP, KV, D * 0.999), dt, 1) > 1
    K = tf.sampled_max_kf_integral(lp, dt, 1)
    assert tf.sampled_radius(lp, tf.IntegralGains(K * 0.999), dt, 1) < 1
    assert tf.sampled_radius(lp, tf.IntegralGains(K * 1.001), dt, 1) > 1


def test_sampled_min_d_des_is_inf_when_the_position_loop_itself_is_unstable():
    # K_E = 1e7 at 1 kHz with one sample of delay: the PD contact mode is unstable
    assert tf.sampled_min_d_des(loop(1e7), KP, KV, 1e-3, 1) == math.inf
    assert tf.sampled_radius(loop(1e7), tf.ImpedanceGains(KP, KV, 1e9), 1e-3, 1) > 1


def test_v3_stiff_surface_needs_a_larger_d_des():
    stiff, soft = 1e5, 3e3
    c_stiff = tf.min_stable_d_des(M_EFF, M_E, D_E, stiff, KP, KV)
    c_soft = tf.min_stable_d_des(M_EFF, M_E, D_E, soft, KP, KV)
    s_stiff = tf.sampled_min_d_des(loop(stiff), KP, KV, 1e-3, 1)
    s_soft = tf.sampled_min_d_des(loop(soft), KP, KV, 1e-3, 1)
    print(f"\nV-3 min D_des (N s/m): continuous {c_stiff:.2f} (K_E={stiff:g}) vs "
          f"{c_soft:.2f} (K_E={soft:g}), ratio {c_stiff / c_soft:.2f}; "
          f"sampled dt=1 ms d=1: {s_stiff:.2f} vs {s_soft:.2f}, ratio {s_stiff / s_soft:.2f}")
    assert c_stiff > c_soft
    assert s_stiff > s_soft


# ---- validation -------------------------------------------------------------------


@pytest.mark.parametrize(("make", "key"), [
    (lambda: tf.ForceLoop(0.0), "m_eff"),
    (lambda: tf.ForceLoop(1.0, -1.0), "M_E"),
    (lambda: tf.ForceLoop(1.0, 0.0, math.nan), "D_E"),
    (lambda: tf.ForceLoop(1.0, 0.0, 0.0, 0.0), "K_E"),
    (lambda: tf.ForceLoop(1.0, 0.0, 0.0, -math.inf), "K_E"),
    (lambda: tf.ImpedanceGains(0.0, 1.0, 1.0), "Kp"),
    (lambda: tf.ImpedanceGains(1.0, -1.0, 1.0), "Kv"),
    (lambda: tf.ImpedanceGains(1.0, 1.0, 0.0), "D_des"),
    (lambda: tf.IntegralGains(-1.0), "K_F"),
    (lambda: tf.DirectGains(math.inf), "K_F"),
    (lambda: tf.sampled_radius(tf.ForceLoop(1.0), tf.DirectGains(0.5), 0.0), "dt"),
    (lambda: tf.sampled_radius(tf.ForceLoop(1.0), tf.DirectGains(0.5), 1e-3, -1), "delay"),
    (lambda: tf.sampled_radius(tf.ForceLoop(1.0), tf.DirectGains(0.5), 1e-3, 1.5), "delay"),
])
def test_invalid_values_name_their_field(make, key):
    with pytest.raises(ConfigError) as e:
        make()
    assert e.value.key == key


def test_dataclasses_are_frozen():
    lp = loop(1e4)
    with pytest.raises(AttributeError):
        lp.K_E = 1.0  # type: ignore[misc]


@pytest.mark.parametrize("law", ["force_impedance", "force_direct", "force_integral"])
def test_the_controllers_force_law_is_the_papers_on_random_inputs(law: str) -> None:
    """The theories write (5.13), (5.20) and (5.22) themselves (``paper_force``); the
    controller runs ``section5.laws.normal_force``. Held against each other on random
    gains, set points, memories and measurements, a wrong law cannot move its own
    prediction along."""
    from forcerig.controller.section5 import laws as laws5

    rng = np.random.default_rng(32)
    for _ in range(500):
        g = laws5.ForceGains(f_des=float(rng.uniform(-20, 20)),
                                  d_des=float(rng.uniform(1, 5000)),
                                  kp=float(rng.uniform(0, 5000)), kv=float(rng.uniform(0, 200)),
                                  k_f=float(rng.uniform(0, 50)))
        memory = float(rng.normal(0, 0.01 if law == "force_impedance" else 1.0))
        f, x, v = (float(a) for a in rng.normal(0, [20, 0.01, 0.1]))
        dt = float(rng.choice([1e-4, 1e-3, 2e-3]))
        st = laws5.ForceState(x_des=memory, integral=memory)
        st_law, F_law = laws5.normal_force(law, st, f, x, v, g, dt)
        mem, F = tf.paper_force(law, memory, f, x, v, g, dt)
        assert F == pytest.approx(F_law, rel=1e-12, abs=1e-12)
        kept = {"force_impedance": st_law.x_des, "force_integral": st_law.integral}
        assert mem == pytest.approx(kept.get(law, memory), rel=1e-12, abs=1e-15)


def test_the_papers_force_law_refuses_what_it_cannot_compute() -> None:
    from forcerig.controller.section5 import laws as laws5

    with pytest.raises(ConfigError, match="D_des > 0"):  # (5.8) divides by D_des
        tf.paper_force("force_impedance", 0.0, 1.0, 0.0, 0.0,
                       laws5.ForceGains(f_des=10.0, d_des=0.0), 1e-3)
    with pytest.raises(ValueError, match="not one of the paper's force laws"):
        tf.paper_force("force_pid", 0.0, 1.0, 0.0, 0.0, laws5.ForceGains(f_des=10.0), 1e-3)
