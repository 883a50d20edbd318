"""Section III of the paper, as kinds of the rows' catalogue (``rig/judging/rows.py``).

Position control under an unmodeled external force: ``predict`` gives the steady state
of the scenario's law ((3.5) for joint PD, (3.9b) for task PD, the solution of the
law's own steady-state equation otherwise, the ultimate bound (3.11) for a sinusoid);
``measure`` holds one run's steady state against it; the ``*_across`` functions judge
a row's claim across its variants (III-2 ... III-5). Tolerances are the project's
targets for these rows; a check that fails says so.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from forcerig.controller.lawbook.paper import build_law
from forcerig.controller.runner import controller_model
from forcerig.controller.section3 import theory
from forcerig.rig import scenario as scen_mod
from forcerig.rig.judging.checks import check, steady_force, verdict
from forcerig.rig.judging.results import Analysis, Check
from forcerig.rig.metrics.figures import SteadyState
from forcerig.rig.scenario import Scenario

TOL_THETA = 1e-3  # rad, III-1: |theta - theta_ss(3.5)|
TOL_TASK = 0.02  # relative, III-2: |dx - K_p^-1 F| / |K_p^-1 F|
TOL_RATIO = 0.10  # relative, III-3..5 ratios and bounds

Results = dict[str, Analysis]  # variant -> its analysis (rig.judging.verdict.analyse_log)


def predict(scen: Scenario) -> dict[str, Any]:
    """The steady state the theory expects of one variant, and its loop's stability."""
    model = controller_model(scen)
    law = build_law(scen, model)
    c = scen.controller
    q_d = np.asarray(c.q_d, dtype=float)
    F = steady_force(scen)
    pt = scen.disturbance.point
    out: dict[str, Any] = {"law": c.law, "force_point": pt, "F_steady": F.tolist()}
    if c.law == "joint_pd":
        kp = c.kp_scale * np.asarray(c.kp)
        th = theory.theta_ss_joint_pd(model, q_d, kp, F, pt)
        out["theta_ss (3.5)"] = th.tolist()
        out["theta_ss linear (3.9a at theta_d)"] = theory.theta_ss_linear(
            model, q_d, kp, F, pt).tolist()
    else:
        th = theory.theta_ss_law(model, law, q_d, F, pt)
        out["theta_ss"] = th.tolist()
    if c.law == "task_pd":
        kp_task = c.kp_scale * np.asarray(c.kp_task)
        out["dx_ss (3.9b)"] = theory.dx_ss_task_pd(kp_task, F).tolist()
    out["tip_ss"] = model.point_position(th, "tip").tolist()
    out["tip_d"] = model.point_position(q_d, "tip").tolist()
    out["point_ss"] = model.point_position(th, pt).tolist()
    out["point_d"] = model.point_position(q_d, pt).tolist()
    out["point_error"] = float(np.linalg.norm(np.subtract(out["point_ss"], out["point_d"])))
    if scen.disturbance.kind == "sinusoid":
        out["bound (3.11), linearised"] = theory.sinusoid_bound(
            model, law, th, F, np.asarray(scen.disturbance.force), scen.disturbance.freq, pt)
    M, D, K = theory.linearise(model, law, th, F, pt)
    poles = theory.closed_loop_poles(M, D, K)
    zpoles = theory.sampled_poles(M, D, K, scen.run.dt, scen_mod.tracker_delay_steps(scen))
    out["max Re(pole), continuous"] = float(np.max(poles.real))
    out["max |pole|, sampled with delay"] = float(np.max(np.abs(zpoles)))
    out["stable (sampled-data)"] = bool(np.max(np.abs(zpoles)) < 1.0)
    return out


def _r(v: Any, nd: int = 6) -> Any:
    return np.round(np.asarray(v, dtype=float), nd).tolist()


def measure(scen: Scenario, pred: dict[str, Any], ss: SteadyState, log: Any) -> list[Check]:
    """One run's steady state against :func:`predict`: the quantity of the law's claim."""
    checks: list[Check] = []
    c = scen.controller
    if scen.disturbance.kind == "sinusoid":
        b = ss.p_dist_bound
        p = pred["bound (3.11), linearised"]
        return [check("ultimate bound |x - x_ss| (3.11), m", round(p, 7), round(b, 7),
                      abs(b - p) / p if p else math.inf, TOL_RATIO, "relative")]
    q = np.asarray(ss.q)
    if c.law == "joint_pd":
        th = np.asarray(pred["theta_ss (3.5)"])
        checks.append(check("theta_ss (3.5), rad", _r(th), _r(q),
                            float(np.max(np.abs(q - th))), TOL_THETA, "rad"))
    elif c.law == "task_pd":
        dx_p = np.asarray(pred["dx_ss (3.9b)"])
        dx_m = np.asarray(ss.tip) - np.asarray(pred["tip_d"])
        checks.append(check("x_ss - x_d (3.9b), m", _r(dx_p), _r(dx_m),
                            float(np.linalg.norm(dx_m - dx_p) / max(np.linalg.norm(dx_p), 1e-12)),
                            TOL_TASK, "relative"))
    else:
        e_p = pred["point_error"]
        e_m = float(np.linalg.norm(np.asarray(ss.p_dist) - np.asarray(pred["point_d"])))
        checks.append(check(f"|x_{scen.disturbance.point} - x_d| (3.10), m", round(e_p, 7),
                            round(e_m, 7), abs(e_m - e_p) / max(e_p, 1e-12), TOL_RATIO,
                            "relative"))
    checks.append(check("converged: spread of q over the window, rad", 0.0, ss.q_spread,
                        ss.q_spread, 1e-4, "rad"))
    return checks


# -- the claim of a row, across its variants ----------------------------------------
def _error_of(res: Analysis, scen: Scenario) -> float:
    """The steady error the row's claim is about, for one variant's analysis."""
    ss = res.steady_state
    pred = res.theory.prediction
    if scen.disturbance.kind == "sinusoid":
        return ss.p_dist_bound
    if scen.controller.law == "joint_pd":
        return float(np.linalg.norm(np.asarray(ss.q) - np.asarray(scen.controller.q_d)))
    if scen.controller.law == "task_pd":
        return float(np.linalg.norm(np.asarray(ss.tip) - np.asarray(pred["tip_d"])))
    return float(np.linalg.norm(np.asarray(ss.p_dist) - np.asarray(pred["point_d"])))


def _pred_error_of(res: Analysis, scen: Scenario) -> float:
    pred = res.theory.prediction
    if scen.disturbance.kind == "sinusoid":
        return float(pred["bound (3.11), linearised"])
    if scen.controller.law == "joint_pd":
        return float(np.linalg.norm(np.asarray(pred["theta_ss (3.5)"]) -
                                    np.asarray(scen.controller.q_d)))
    if scen.controller.law == "task_pd":
        return float(np.linalg.norm(pred["dx_ss (3.9b)"]))
    return float(pred["point_error"])


def _errors(scen: Scenario, results: Results) -> tuple[list[str], dict[str, Scenario],
                                                        dict[str, float], dict[str, float]]:
    """(variant names, their scenarios, measured errors, predicted errors)."""
    names = list(results)
    vs = {n: scen_mod.variant(scen, n) for n in names}
    return (names, vs, {n: _error_of(results[n], vs[n]) for n in names},
            {n: _pred_error_of(results[n], vs[n]) for n in names})


def configuration_across(scen: Scenario, results: Results) -> list[Check]:
    """III-2: with task PD (3.3b) the tip error K_p^-1 F is the same in every configuration."""
    names = list(results)
    if len(names) < 2:
        return []
    base = names[0]
    out = []
    for n in names[1:]:
        dxb = np.asarray(results[base].steady_state.tip) - np.asarray(
            results[base].theory.prediction["tip_d"])
        dxn = np.asarray(results[n].steady_state.tip) - np.asarray(
            results[n].theory.prediction["tip_d"])
        rel = float(np.linalg.norm(dxn - dxb) / np.linalg.norm(dxb))
        out.append(check(f"x_ss - x_d independent of configuration ({base} vs {n})",
                         _r(dxb), _r(dxn), rel, TOL_TASK, "relative"))
    return out


def _against_base(scen: Scenario, results: Results) -> Iterator[tuple[str, str, dict[
        str, Scenario], dict[str, float], dict[str, float]]]:
    """(base, variant, scenarios, measured errors, predicted errors) for every variant
    after the first, which is the base the row compares them with."""
    if len(results) < 2:
        return
    names, vs, e, p = _errors(scen, results)
    for n in names[1:]:
        yield names[0], n, vs, e, p


def kp_ratio_across(scen: Scenario, results: Results) -> list[Check]:
    """III-3: the steady error scales as 1/K_p, and as (3.5) says exactly."""
    out = []
    for base, n, vs, e, p in _against_base(scen, results):
        k = vs[n].controller.kp_scale / vs[base].controller.kp_scale
        ratio = e[base] / e[n]
        out.append(check(f"error ratio {base}/{n} (1/Kp: {k:g})", k, round(ratio, 4),
                         abs(ratio - k) / k, TOL_RATIO, "relative"))
        pr = p[base] / p[n]
        out.append(check(f"error ratio {base}/{n} vs (3.5) exactly", round(pr, 4),
                         round(ratio, 4), abs(ratio - pr) / pr, TOL_RATIO, "relative"))
    return out


def force_ratio_across(scen: Scenario, results: Results) -> list[Check]:
    """III-4: the ultimate bound (3.11) grows in proportion to the force's variation."""
    out = []
    for base, n, vs, e, _ in _against_base(scen, results):
        a = (np.linalg.norm(vs[n].disturbance.force) /
             np.linalg.norm(vs[base].disturbance.force))
        ratio = e[n] / e[base]
        out.append(check(f"bound ratio {n}/{base} (force variation x{a:g})", a,
                         round(ratio, 4), abs(ratio - a) / a, TOL_RATIO, "relative"))
    return out


def shrinks_across(scen: Scenario, results: Results) -> list[Check]:
    """III-5: the error at the disturbed point shrinks from each variant to the next."""
    if len(results) < 2:
        return []
    names, _, e, p = _errors(scen, results)
    out = []
    for prev, n in itertools.pairwise(names):
        out.append(verdict(f"error at the point shrinks: {prev} -> {n}",
                           f"{p[prev]:.5f} -> {p[n]:.5f}", f"{e[prev]:.5f} -> {e[n]:.5f}",
                           e[n] < e[prev]))
    return out
