"""Sections IV and V of the paper, as kinds of the rows' catalogue (``rig/judging/rows.py``).

``p_*`` say what the theory expects of one variant, ``m_*`` hold that variant's log
against it, ``*_across`` judge a row's claim across its variants or across the
bisections of V-2, V-3 and V-6 (Section III's kinds are in ``rig/judging/section3.py``; which
row uses which is said by the row's own scenario, in its ``[row]`` table). Tolerances
are the project's targets for each row; a check that fails says so, it is never
loosened here to pass.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from forcerig.bus.wire import schema
from forcerig.rig.judging.checks import check, verdict
from forcerig.rig.judging.results import Analysis, Check
from forcerig.rig.metrics.figures import SteadyState
from forcerig.rig.metrics.logtable import column
from forcerig.rig.scenario import Scenario

TOL_REL = 0.05  # relative agreement of a steady quantity with its prediction


def _push(scen: Scenario) -> np.ndarray:
    from forcerig.rig.judging.checks import steady_force

    return steady_force(scen)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) /
                 max(float(np.linalg.norm(b)), 1e-12))


def _r(v: Any, nd: int = 5) -> Any:
    return np.round(np.asarray(v, dtype=float), nd).tolist()


def _tips(log: Any) -> tuple[np.ndarray, np.ndarray]:
    truths = log.get(schema.TRUTH)
    return column(truths, "t", float), column(truths, "tip_W", float)


def _impulse(scen: Scenario) -> np.ndarray:
    d = scen.disturbance
    F = np.asarray(d.force, dtype=float)
    if d.kind == "pulse":
        return F * (min(d.t_off, scen.run.duration) - d.t_on)
    raise ValueError("the impulse needs a pulse disturbance")


# -- predictions ------------------------------------------------------------------
def p_spring(scen: Scenario) -> dict[str, Any]:
    """IV-1: x_des - x_ref = K_des^-1 F; the PD adds K_p^-1 F (3.9b)."""
    F = _push(scen)
    k_des = np.asarray(scen.controller.k_des)[3:]
    kp = scen.controller.kp_scale * np.asarray(scen.controller.kp_task)[3:]
    comp = scen.controller.compensation == "exact"
    return {"x_des - x_ref = F/K_des": (F / k_des).tolist(),
            "tip displacement": (F / k_des + (0 if comp else F / kp)).tolist()}


def p_damper(scen: Scenario) -> dict[str, Any]:
    """IV-2/IV-3: K_des = 0: the displacement is the pulse's impulse over D_des."""
    d_des = np.asarray(scen.controller.d_des)[3:]
    return {"tip displacement = impulse/D_des": (_impulse(scen) / d_des).tolist()}


def p_guarded(scen: Scenario) -> dict[str, Any]:
    """IV-4: free-space speed f_des/D_des; in contact the force becomes f_des."""
    c = scen.controller
    f_des = np.asarray(c.f_des_b)[3:]
    return {"approach speed f_des/D_des, m/s": float(np.linalg.norm(f_des) / c.d_des[3]),
            "contact force, N": float(np.linalg.norm(f_des))}


def p_rcc(scen: Scenario) -> dict[str, Any]:
    """IV-5: with B != I the tool turns about b: tip moves by x_b + phi x (p_tip - p_b)."""
    from forcerig.controller.runner import controller_model

    c = scen.controller
    F = _push(scen)
    model = controller_model(scen)
    R, p_tip = model.tip_pose(np.asarray(c.q_d))
    p_b = p_tip + R @ np.asarray(c.r_tb)
    k = np.asarray(c.k_des)
    tau_b = np.cross(p_tip - p_b, F)  # the push moved to b (B^T), on the arm
    phi = tau_b / k[:3]
    x_b = F / k[3:]
    kp = c.kp_scale * np.asarray(c.kp_task)[3:]
    pd = np.zeros(3) if c.compensation == "exact" else F / kp  # the tracking error (3.9b)
    return {"rotation about b, rad": phi.tolist(), "b displacement, m": x_b.tolist(),
            "tip displacement, m": (x_b + np.cross(phi, p_tip - p_b) + pd).tolist(),
            "centre of compliance b": p_b.tolist()}


def p_compensation(scen: Scenario) -> dict[str, Any]:
    """IV-6 (4.2): the steady error is K_p^-1 (F - F_appr): 0 for the exact force."""
    c = scen.controller
    F = _push(scen)
    kp = c.kp_scale * np.asarray(c.kp_task)[3:]
    if c.compensation == "exact":
        residual = np.zeros(3)
    elif c.compensation == "approx":
        residual = F - (c.comp_scale * F - np.asarray(c.comp_bias)[3:])
    else:
        residual = F
    return {"tip error K_p^-1 (F - F_appr), m": (residual / kp).tolist()}


def p_force(scen: Scenario) -> dict[str, Any]:
    """V rows: the force loop's stability, continuous and sampled (controller.section5.theory)."""
    from forcerig.rig.judging.contact_theory import force_prediction

    return force_prediction(scen)


def p_contact_pd(scen: Scenario) -> dict[str, Any]:
    """V-1: joint PD in contact with a spring surface reaches the steady state of (5.5)."""
    from forcerig.rig.judging.contact_theory import contact_pd_steady_state

    return contact_pd_steady_state(scen)


# -- checks of one run: (scenario, prediction, steady state, log) -> checks ----------
def m_tip_displacement(scen: Scenario, pred: dict[str, Any], ss: SteadyState,
                       log: Any) -> list[Check]:
    """IV-1 ... IV-3: the tip's steady displacement against the predicted one."""
    _, tip = _tips(log)
    got = np.asarray(ss.tip) - tip[0]
    key = "tip displacement" if "tip displacement" in pred else "tip displacement = impulse/D_des"
    want = np.asarray(pred[key])
    return [check(f"{key}, m", _r(want), _r(got), _rel(got, want), TOL_REL, "relative")]


def m_no_drift(scen: Scenario, pred: dict[str, Any], ss: SteadyState,
               log: Any) -> list[Check]:
    """IV-3: K_des = 0 leaves the tip where the push left it: no drift back after it."""
    _, tip = _tips(log)
    want = np.asarray(pred["tip displacement = impulse/D_des"])
    drift = float(np.linalg.norm(tip[-1] - tip[int(len(tip) * (1 - scen.run.settle))]))
    return [check("drift after release, m", 0.0, round(drift, 7),
                  drift / max(float(np.linalg.norm(want)), 1e-12), 0.01,
                  "relative to the displacement")]


def m_guarded(scen: Scenario, pred: dict[str, Any], ss: SteadyState,
              log: Any) -> list[Check]:
    """IV-4: the approach speed in free space, then the contact force."""
    from forcerig.rig.metrics.analysis import force_metrics

    t, tip = _tips(log)
    fm = force_metrics(log, scen, pred["contact force, N"])
    tc = fm.first_contact_s
    if tc is None:
        return [verdict("contact made", "yes", "no", False)]
    v = np.linalg.norm(np.diff(tip, axis=0), axis=1) / scen.run.dt
    sel = (t[1:] > tc - 0.15) & (t[1:] < tc - 0.05)
    speed = float(np.median(v[sel])) if sel.any() else math.nan
    want = pred["approach speed f_des/D_des, m/s"]
    f = fm.mean_force_window
    return [check("free-space speed, m/s", round(want, 6), round(speed, 6),
                  abs(speed - want) / want, TOL_REL, "relative"),
            check("contact force, N", pred["contact force, N"], round(f, 4),
                  abs(f - pred["contact force, N"]) / pred["contact force, N"],
                  TOL_REL, "relative")]


def m_rcc(scen: Scenario, pred: dict[str, Any], ss: SteadyState, log: Any) -> list[Check]:
    """IV-5: the tip moves as a rotation about the centre of compliance b."""
    _, tip = _tips(log)
    got = np.asarray(ss.tip) - tip[0]
    want = np.asarray(pred["tip displacement, m"])
    return [check("tip displacement (rotation about b), m", _r(want), _r(got),
                  _rel(got, want), 0.10, "relative")]


def m_compensation(scen: Scenario, pred: dict[str, Any], ss: SteadyState,
                   log: Any) -> list[Check]:
    """IV-6: the steady tip error K_p^-1 (F - F_appr); with the exact force, none."""
    _, tip = _tips(log)
    want = np.asarray(pred["tip error K_p^-1 (F - F_appr), m"])
    got = np.asarray(ss.tip) - tip[0]
    if scen.controller.compensation == "exact":  # "no steady error": against the PD's
        kp = scen.controller.kp_scale * np.asarray(scen.controller.kp_task)[3:]
        pd = float(np.linalg.norm(_push(scen) / kp))
        return [check("steady tip error with exact f, m", 0.0, _r(got, 6),
                      float(np.linalg.norm(got)) / pd, 0.01,
                      "relative to the uncompensated K_p^-1 F")]
    return [check("steady tip error K_p^-1 (F - F_appr), m", _r(want, 6), _r(got, 6),
                  _rel(got, want), 0.10, "relative")]


def m_contact_pd(scen: Scenario, pred: dict[str, Any], ss: SteadyState,
                 log: Any) -> list[Check]:
    """V-1: the joint angles of (5.5) and the contact force (5.4)."""
    from forcerig.rig.metrics.analysis import force_metrics

    th = np.asarray(pred["theta_ss (5.5)"])
    q = np.asarray(ss.q)
    fm = force_metrics(log, scen, pred["contact force (5.4), N"])
    f = fm.mean_force_window
    return [check("theta_ss (5.5), rad", _r(th, 6), _r(q, 6), float(np.max(np.abs(q - th))),
                  1e-3, "rad"),
            check("contact force k_c(x_ss) (5.4), N", round(pred["contact force (5.4), N"], 4),
                  round(f, 4), abs(f - pred["contact force (5.4), N"]) /
                  pred["contact force (5.4), N"], TOL_REL, "relative")]


#: The prediction's key for the class of the theory replayed at a realtime run's own timing.
AT_RUN_TIMING = "class at the run's timing (replayed)"


def m_force_loop(scen: Scenario, pred: dict[str, Any], ss: SteadyState,
                 log: Any) -> list[Check]:
    """V-2 ... V-6: the force loop converges to f_des where the sampled-data theory says:
    at the scenario's delay, or for a realtime run at the timing it had (its replay,
    ``AT_RUN_TIMING`` in the prediction, ``rig.judging.verdict.compare``).

    What it measured goes into the prediction under ``measured``: the row's checks
    across variants (:func:`force_laws_across`, :func:`bouncing_across`) read it.
    """
    from forcerig.rig.metrics.analysis import force_metrics

    fm = force_metrics(log, scen)
    expect = pred.get(AT_RUN_TIMING) or (
        "converged" if pred.get("stable (sampled-data)") else "unstable")
    got = fm.cls
    ok = class_agrees(expect, got)
    theory = "at the run's timing" if AT_RUN_TIMING in pred else "sampled-data theory"
    checks = [verdict(f"force loop ({theory}: {expect})", expect,
                      f"{got} (f {fm.mean_force_window:.3g} N, swing "
                      f"{fm.swing_window:.3g} N, {fm.contact_losses} contact "
                      "losses)", ok)]
    if got == "converged":
        checks.append(check("steady force f -> f_des, N", scen.controller.f_des,
                            round(fm.mean_force_window, 4),
                            fm.error_window / scen.controller.f_des, TOL_REL, "relative"))
    pred["measured"] = fm
    return checks


# -- the claim across variants: (scenario, variant -> analysis) -> checks -------------
def force_laws_across(scen: Scenario, results: dict[str, Analysis]) -> list[Check]:
    """V-5 and the demo: the paper's claims of (5.20) (K_F < 1 converges, K_F > 1 does
    not, with any delay) and of (5.22) (integral feedback holds f_des)."""
    out = []
    for res in results.values():
        pred = res.theory.prediction
        k_f = float(pred.get("k_f", math.nan))
        cls = pred["measured"].cls
        if pred.get("law") == "force_integral":
            want, what = "converged", f"integral K_F = {k_f:g}: holds f_des"
        elif pred.get("law") == "force_direct":
            want = "converged" if k_f < 1 else "unstable"
            what = f"K_F = {k_f:g}: {want}"
        else:
            continue
        out.append(verdict(what, want, cls, class_agrees(want, cls)))
    return out


def class_agrees(expect: str, got: str) -> bool:
    """Whether a measured force class bears out ``expect`` ("converged" or "unstable").

    "converged" needs exactly that; "unstable" needs evidence of it (:data:`~forcerig.rig.
    metrics.analysis.UNSTABLE_CLASSES`: a growth after the contact transient, or contact
    that keeps breaking), so that an oscillation dying out, an arm the plant held, or
    bounces at the impact alone do not pass for an unstable loop.
    """
    from forcerig.rig.metrics.analysis import UNSTABLE_CLASSES

    return got == "converged" if expect == "converged" else got in UNSTABLE_CLASSES


def bouncing_across(scen: Scenario, results: dict[str, Analysis]) -> list[Check]:
    """V-4: on a soft surface with too little damping the tool bounces."""
    out = []
    for res in results.values():
        fm = res.theory.prediction["measured"]
        out.append(verdict("bouncing: contact breaks and remakes persistently",
                           ">= 3 contact losses, still in the settle window",
                           f"{fm.contact_losses}, {fm.contact_losses_window} in the window "
                           f"({fm.cls})", fm.cls == "bouncing"))
    return out


TOL_THRESHOLD = 0.20  # measured threshold against the sampled-data prediction
ORDER_OF_MAGNITUDE = (10 ** 0.5, 10 ** 1.5)  # "about an order of magnitude"


def _predicted_threshold(scen: Scenario, variant: str) -> dict[str, float]:
    """The thresholds the theory predicts for a variant (computed once per scenario and
    variant: the bisections' checks and V-3's ratio both ask)."""
    return dict(_threshold_of(scen.to_json(), variant))


@functools.lru_cache(maxsize=32)
def _threshold_of(scen_json: str, variant: str) -> dict[str, float]:
    from forcerig.rig import scenario as scen_mod

    scen = scen_mod.from_json(scen_json)
    v = scen_mod.variant(scen, variant) if variant else scen
    p = p_force(v)
    if scen.bisect.key == "controller.d_des_n":
        return {"sampled": p["min stable D_des, sampled-data, N s/m"],
                "1-D": p["min stable D_des, 1-D sampled, N s/m"],
                "continuous": p.get("min stable D_des (5.13) Routh-Hurwitz, N s/m", 0.0)}
    return {"sampled": p["max stable K_F, sampled-data, 1/s"],
            "1-D": p["max stable K_F, 1-D sampled, 1/s"],
            "continuous": p["max stable K_F (5.23) Routh-Hurwitz, 1/s"]}


def threshold_checks(scen: Scenario, bisections: dict[str, Any]) -> list[Check]:
    """Every measured threshold against the sampled-data theory (20%)."""
    out: list[Check] = []
    what = ("smallest stable D_des, N s/m" if scen.bisect.key == "controller.d_des_n"
            else "largest stable K_F, 1/s")
    for name, b in bisections.items():
        if b.failure:
            out.append(verdict(f"{name}: {what} by bisection", "a threshold", b.failure, False))
            continue
        p = _predicted_threshold(scen, "" if name == "base" else name)
        m = b.threshold
        out.append(check(f"{name}: {what} (bisection [{b.lo:.4g}, {b.hi:.4g}]; Routh-Hurwitz "
                         f"{p['continuous']:.4g}, 1-D sampled {p['1-D']:.4g})",
                         round(p["sampled"], 4), round(m, 4),
                         abs(m - p["sampled"]) / p["sampled"], TOL_THRESHOLD,
                         "relative to the sampled-data prediction"))
    return out


def order_of_magnitude_across(scen: Scenario, bisections: dict[str, Any]) -> list[Check]:
    """V-3: the smallest stable D_des on the blackboard is "about an order of magnitude"
    above the cardboard's (measured ratio within 10^0.5 ... 10^1.5)."""
    ok = {n: b for n, b in bisections.items() if not b.failure}
    if not {"blackboard", "cardboard"} <= ok.keys():
        return []
    ratio = ok["blackboard"].threshold / ok["cardboard"].threshold
    pr = (_predicted_threshold(scen, "blackboard")["sampled"] /
          _predicted_threshold(scen, "cardboard")["sampled"])
    lo, hi = ORDER_OF_MAGNITUDE
    return [verdict("D_des ratio blackboard/cardboard: 'an order of magnitude'",
                    f"10 (theory, sampled: {pr:.3g})", f"{ratio:.3g}", lo <= ratio <= hi)]


# -- a law of the user's own (controller.lawbook): its theory, when it gives one, and
# -- what the run measured ------------------------------------------------------------
SETTLED_TIP_SPREAD = 1e-3  # m: a free-space law has settled when its tip moves less


def p_law_theory(scen: Scenario) -> dict[str, Any]:
    """What the law's own theory (``ControlLaw.theory``) predicts; without one, only what
    kind of law it is (the run is then judged by its measured behaviour alone)."""
    from forcerig.controller.lawbook import find as lawfind
    from forcerig.errors import LawError

    c = scen.controller
    cls = lawfind.law_class(c.law)
    out: dict[str, Any] = {"law class": f"{cls.__module__}:{cls.__qualname__}",
                           "contact": cls.contact}
    try:
        th = cls.theory(lawfind.law_params(cls, c.params, c.law), scen)
    except Exception as exc:
        raise LawError(f"its theory raised {type(exc).__name__}: {exc}", law=c.law) from exc
    if th is None:
        out["theory"] = "none given: judged by what the run measured"
        return out
    if not isinstance(th, dict) or not isinstance(th.get("stable"), bool):
        raise LawError("its theory must return None or a dict with 'stable': bool, got "
                       f"{th!r}", law=c.law)
    return {**out, **th, "stable (law's theory)": th["stable"]}


def m_law_measured(scen: Scenario, pred: dict[str, Any], ss: SteadyState,
                   log: Any) -> list[Check]:
    """A user's law by its measured behaviour, held against its theory when it says
    whether the loop is stable, else against the law's purpose: a contact law's force
    loop converges to f_des (as :func:`m_force_loop` measures it), a free-space law's tip
    settles (moves less than 1 mm over the settle window)."""
    from forcerig.rig.metrics.analysis import force_metrics

    theory = pred.get("stable (law's theory)")
    expect = theory is not False
    said = f"law's theory: {'stable' if theory else 'unstable'}" if theory is not None \
        else "no theory: the law's purpose"
    if pred.get("contact"):
        fm = force_metrics(log, scen)
        pred["measured"] = fm
        stable = fm.cls == "converged"
        f, sw = (math.nan if x is None else x for x in (fm.mean_force_window, fm.swing_window))
        what = f"{fm.cls} (f {f:.3g} N, swing {sw:.3g} N)"
        checks = [verdict(f"force loop holds f_des ({said})", "converged" if expect
                          else "unstable", what,
                          class_agrees("converged" if expect else "unstable", fm.cls))]
        if stable:
            checks.append(check("steady force f -> f_des, N", scen.controller.f_des,
                                round(fm.mean_force_window, 4),
                                fm.error_window / scen.controller.f_des, TOL_REL,
                                "relative"))
        return checks
    spread = ss.tip_spread
    settled = spread < SETTLED_TIP_SPREAD
    what = f"spread {spread:.3g} m"
    stops = log.events("limit_stop")
    if stops:  # the plant stopped the run as unstable: whatever its last steps did
        settled, what = False, f"stopped early by the plant's limits ({stops[0].detail})"
    return [verdict(f"tip settles, spread over the settle window < {SETTLED_TIP_SPREAD:g} m "
                    f"({said})", "settles" if expect else "does not settle", what,
                    settled == expect)]
