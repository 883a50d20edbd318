"""Sections IV and V laws, F/T compensation and force metrics against hand values."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from forcerig.controller import ftcomp
from forcerig.controller.section4 import laws as laws4
from forcerig.controller.section4.laws import Impedance, ImpedanceState
from forcerig.controller.section5 import laws as laws5
from forcerig.controller.section5.laws import ForceGains, ForceState
from forcerig.errors import ConfigError
from forcerig.rig import scenario
from forcerig.rig.metrics.analysis import Log, force_metrics

DT = 0.001
Z6 = np.zeros(6)


def imp(m=0.0, d=0.0, k=0.0, f_des=Z6) -> Impedance:
    return Impedance(np.full(6, m), np.full(6, d), np.full(6, k), f_des)


def test_spring_axis_is_algebraic_x_equals_minus_f_over_k() -> None:
    p = imp(k=500.0)
    f = np.array([0, 0, 0, 10.0, -5.0, 0])
    st = laws4.impedance_step(ImpedanceState(Z6, Z6), f, p, DT)
    assert np.allclose(st.x, -f / 500.0)  # (4.1): K x = -(f - f_des)


def test_damper_axis_integrates_the_force_over_d_des() -> None:
    p = imp(d=200.0)
    st = ImpedanceState(Z6, Z6)
    f = np.array([0, 0, 0, -20.0, 0, 0])  # the arm is pushed: f = -F
    for _ in range(500):
        st = laws4.impedance_step(st, f, p, DT)
    assert st.x[3] == pytest.approx(20.0 * 0.5 / 200.0, rel=1e-9)  # impulse / D_des
    assert st.v[3] == pytest.approx(20.0 / 200.0, rel=1e-9)


def test_first_and_second_order_axes_settle_at_the_spring_value() -> None:
    f = np.array([0, 0, 0, -10.0, 0, 0])
    for p in (imp(d=50.0, k=1000.0), imp(m=2.0, d=100.0, k=1000.0)):
        st = ImpedanceState(Z6, Z6)
        for _ in range(5000):
            st = laws4.impedance_step(st, f, p, DT)
        assert st.x[3] == pytest.approx(0.01, rel=1e-6)


def test_f_des_shifts_the_equilibrium_and_empty_axes_are_refused() -> None:
    p = imp(k=100.0, f_des=np.array([0, 0, 0, 0, 0, 5.0]))
    st = laws4.impedance_step(ImpedanceState(Z6, Z6), Z6, p, DT)
    assert st.x[5] == pytest.approx(0.05)
    with pytest.raises(ConfigError, match="no impedance"):
        imp()


def test_wrench_at_moves_the_torque_to_b() -> None:
    f = np.array([0, 0, 0, 0, 10.0, 0])
    w = laws4.wrench_at(f, np.zeros(3), np.array([0, 0, 0.1]))
    # torque about b = (p_tip - p_b) x f = (0,0,-0.1) x (0,10,0) = (1, 0, 0)
    assert np.allclose(w, [1.0, 0, 0, 0, 10.0, 0])


def test_select_replaces_the_component_along_n() -> None:
    n = np.array([0, 0, -1.0])
    F = laws5.select(np.array([1, 2, 3, 4, 5, 6.0]), n, 7.0)
    assert np.allclose(F, [1, 2, 3, 4, 5, -7.0])


def test_force_laws_by_hand() -> None:
    g = ForceGains(f_des=10.0, d_des=100.0, kp=1000.0, kv=50.0, k_f=0.5)
    assert laws5.direct_force(14.0, g) == pytest.approx(0.5 * 4 + 10)  # (5.20)
    st, F = laws5.integral_force(ForceState(integral=1.0), 14.0, g, DT)  # (5.22)
    assert st.integral == pytest.approx(1.0 + DT * 4)
    assert F == pytest.approx(10 - 0.5 * (1.0 + DT * 4))
    st, F = laws5.impedance_force(ForceState(x_des=0.002), 14.0, 0.001, 0.1, g, DT)
    x_des = 0.002 - DT * 4 / 100.0  # (5.10) with M_des = 0
    assert st.x_des == pytest.approx(x_des)
    assert F == pytest.approx(-1000 * (0.001 - x_des) - 50 * 0.1)  # (5.13)
    with pytest.raises(ConfigError):
        ForceGains(f_des=1.0, d_des=-1.0)
    with pytest.raises(ConfigError):
        ForceGains(f_des=1.0, k_f=math.nan)
    # a negative K_F is (5.20) still (the theory scans it; the scenario refuses it: config)
    assert laws5.direct_force(14.0, ForceGains(f_des=10.0, k_f=-0.5)) == pytest.approx(8.0)


def test_ft_compensation_leaves_the_external_force() -> None:
    tool = ftcomp.ToolLoad(1.0, np.array([0, 0, 0.06]))
    R0 = np.eye(3)
    bias = np.array([0.1, -0.2, 0.05, 1.0, 2.0, -3.0])
    offset = ftcomp.tare_offset(ftcomp.weight_wrench_S(tool, R0) + bias, tool, R0)
    assert np.allclose(offset, bias)
    c, s = math.cos(0.4), math.sin(0.4)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # the wrist turned
    F_ext_S = np.array([0, 3.0, -4.0])
    tip = np.array([0, 0, 0.12])
    ext = np.concatenate([np.cross(tip, F_ext_S), F_ext_S])
    reading = ftcomp.weight_wrench_S(tool, R) + bias + ext
    got = ftcomp.external_wrench_S(reading, offset, tool, R)
    assert np.allclose(got, ext)
    f = ftcomp.arm_force_at_tip_W(got, R, tip)  # the arm exerts the opposite force
    assert np.allclose(f[3:], -R @ F_ext_S)
    assert np.allclose(f[:3], 0)  # a pure force at the tip has no torque about it


def test_the_plain_float_forms_are_their_matrix_formulas_on_random_inputs() -> None:
    """select, the tool's weight and the wrench at the tip are written in plain floats for
    speed: each equals its formula in matrices, to rounding, on random inputs."""
    rng = np.random.default_rng(31)
    for _ in range(200):
        R = Rotation.random(random_state=rng).as_matrix()
        tool = ftcomp.ToolLoad(float(rng.uniform(0, 3)), rng.standard_normal(3) * 0.1)
        f_S = R.T @ (tool.mass * ftcomp.G_W)
        np.testing.assert_allclose(ftcomp.weight_wrench_S(tool, R),
                                   np.concatenate([np.cross(tool.com_S, f_S), f_S]),
                                   rtol=0, atol=1e-12)
        ext, r = rng.standard_normal(6) * 10, rng.standard_normal(3) * 0.2
        torque_tip = ext[:3] - np.cross(r, ext[3:])
        np.testing.assert_allclose(ftcomp.arm_force_at_tip_W(ext, R, r),
                                   -np.concatenate([R @ torque_tip, R @ ext[3:]]),
                                   rtol=0, atol=1e-12)
        n = rng.standard_normal(3)
        n /= np.linalg.norm(n)
        F, F_E = rng.standard_normal(6) * 10, float(rng.standard_normal() * 10)
        E_Et = np.eye(3) - np.outer(n, n)  # (5.12): the complement of n
        np.testing.assert_allclose(laws5.select(F, n, F_E),
                                   np.concatenate([F[:3], E_Et @ F[3:] + n * F_E]),
                                   rtol=0, atol=1e-12)


def _log(forces: list[float], contact: list[bool], events: list[dict] | None = None) -> Log:
    truths = [{"t": i * DT, "f_contact_W": [0, 0, f], "in_contact": c,
               "tip_W": [0, 0, 0], "p_dist_W": [0, 0, 0]} for i, (f, c) in
              enumerate(zip(forces, contact, strict=True))]
    log = Log(Path("synthetic.mcap"))
    log.topics["forcerig/plant/truth"] = truths
    log.topics["forcerig/event/plant"] = events or []
    return log


SCEN = scenario.from_dict({"environment": {"kind": "wall", "normal": [0, 0, 1.0]},
                           "controller": {"f_des": 10.0}, "run": {"settle": 0.3}})


def test_force_metrics_classes() -> None:
    n = 2000
    t = np.arange(n) * DT
    conv = 10 + 5 * np.exp(-t / 0.05) * np.cos(60 * t)
    m = force_metrics(_log(list(conv), [True] * n), SCEN)
    assert m.cls == "converged" and m.error_window < 0.01
    assert m.envelope_rate_per_s < -5
    osc = 10 + 3 * np.sin(2 * np.pi * 7 * t)
    m = force_metrics(_log(list(osc), [True] * n), SCEN)
    assert m.cls == "oscillating" and m.oscillation_hz == pytest.approx(7, abs=1.0)
    bounce = [12.0 if (i // 100) % 2 else 0.0 for i in range(n)]
    m = force_metrics(_log(bounce, [f > 0 for f in bounce]), SCEN)
    assert m.cls == "bouncing" and m.contact_losses >= 9
    stop = {"node": "plant", "kind": "limit_stop", "step": n - 1, "send_ns": 0,
            "severity": "error", "detail": "a joint at its limit"}
    m = force_metrics(_log(list(conv), [True] * n, [stop]), SCEN)
    assert m.cls == "diverging" and m.stopped_by_limit


def test_bounces_at_the_impact_alone_are_not_bouncing() -> None:
    """Three losses within 60 ms of the first contact, then a steady 10 N: the impact
    bounced, the loop did not. Bouncing is contact that still breaks in the settle
    window (V-4's 'persistently')."""
    n = 2000
    contact = [False] * 100 + [True] * n
    for start in (120, 140, 160):  # three short lift-offs right after the impact
        for i in range(start, start + 5):
            contact[i] = False
    force = [10.0 if c else 0.0 for c in contact]
    m = force_metrics(_log(force, contact), SCEN)
    assert m.contact_losses == 3 and m.contact_losses_window == 0
    assert m.cls == "converged"


def test_the_impacts_peak_is_not_a_growth() -> None:
    """A 60 N impact dying out within 0.1 s, then 10 N held: converged, not diverging
    (the growth test starts after the contact transient); a force error that doubles
    after it is diverging."""
    n = 3000
    t = np.arange(n) * DT
    impact = 10 + 50 * np.exp(-t / 0.02)
    m = force_metrics(_log(list(impact), [True] * n), SCEN)
    assert m.cls == "converged"
    growing = 10 + 0.5 * np.exp(t / 0.6) * np.sin(2 * np.pi * 5 * t)
    m = force_metrics(_log(list(growing), [True] * n), SCEN)
    assert m.cls == "diverging"


def test_contact_broken_for_good_is_contact_lost_not_converged() -> None:
    """Contact made, the force growing, then the tool thrown off the surface and never back
    (a direct K_F = 1.5 demo run did it with a busy core): 0 N over the settle window is
    no convergence to f_des; it is evidence of the unstable loop that threw it off."""
    n = 2000
    t = np.arange(n) * DT
    force = [float(10 + 2 * np.exp(k * DT / 0.1) * np.sin(60 * k * DT)) if k < 600 else 0.0
             for k in range(n)]
    contact = [k >= 50 and k < 600 for k in range(n)]
    force = [f if c else 0.0 for f, c in zip(force, contact, strict=True)]
    m = force_metrics(_log(force, contact), SCEN)
    assert m.contact_losses == 1 and m.mean_force_window == 0.0
    assert m.cls == "contact lost"
    assert t[-1] > 1.5  # the window is well after the loss


@pytest.mark.parametrize("got, unstable", [("diverging", True), ("bouncing", True),
                                           ("contact lost", True),
                                           ("oscillating", False), ("held", False),
                                           ("no data", False), ("converged", False)])
def test_only_a_growth_or_persistent_bouncing_bears_out_an_unstable_claim(got: str,
                                                                          unstable: bool) -> None:
    from forcerig.rig.judging.claims import class_agrees

    assert class_agrees("unstable", got) is unstable
    assert class_agrees("converged", got) is (got == "converged")


def test_a_tracker_that_cannot_be_stable_is_refused_before_the_run(tmp_path: Path) -> None:
    import subprocess
    import sys

    out = tmp_path / "x.mcap"
    p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-2", "--set",
                        "controller.kv_task=[0.8,0.8,0.8,150,150,150]", "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "cannot be stable" in p.stderr and "III-2.toml" in p.stderr
    assert not out.exists()


def test_a_force_law_without_a_surface_is_refused() -> None:
    with pytest.raises(ConfigError, match="needs a surface"):
        scenario.from_dict({"controller": {"law": "force_direct"}}, "f.toml")
