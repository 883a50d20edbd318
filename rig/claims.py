"""Predictions and checks of the rows of Sections IV and V (the claims table).

For every row: ``predict`` says what the theory expects of one variant, ``check``
holds that variant's log against it, and ``row`` judges the claim across variants
(and, for V-2, V-3 and V-6, across a bisection of runs). Section III's live in
``rig.verdict``. Tolerances are the project's targets for each row; a check that fails
says so, it is never loosened here to pass.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from forcerig.rig.scenario import Scenario

Check = dict[str, Any]
TOL_REL = 0.05  # relative agreement of a steady quantity with its prediction


def _check(*args: Any, **kw: Any) -> Check:
    from forcerig.rig.checks import check

    return check(*args, **kw)


def _verdict(quantity: str, predicted: Any, measured: Any, ok: bool) -> Check:
    return {"quantity": quantity, "predicted": predicted, "measured": measured,
            "error": 0.0 if ok else 1.0, "tol": 0.0, "unit": "",
            "verdict": "agrees" if ok else "DISAGREES"}


def row_of(scen: Scenario) -> str:
    """The row id (``IV-1``) of a scenario; ``force`` for any other force-law scenario.

    A scenario of one's own (the demo, a sweep's) with a Section V force law is judged
    like V-2 ... V-6: its force loop against the sampled-data prediction.
    """
    if scen.run.id not in PREDICT and scen.controller.law.startswith("force_"):
        return "force"
    return scen.run.id


def _push(scen: Scenario) -> np.ndarray:
    from forcerig.rig.checks import steady_force

    return steady_force(scen)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) /
                 max(float(np.linalg.norm(b)), 1e-12))


def _r(v: Any, nd: int = 5) -> Any:
    return np.round(np.asarray(v, dtype=float), nd).tolist()


def _tips(log: Any) -> tuple[np.ndarray, np.ndarray]:
    truths = log.get("plant/truth")
    return (np.asarray([m["t"] for m in truths]), np.asarray([m["tip_W"] for m in truths]))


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
    """V rows: the force loop's stability, continuous and sampled (controller.theory_force)."""
    from forcerig.rig.force_theory import force_prediction

    return force_prediction(scen)


def p_contact_pd(scen: Scenario) -> dict[str, Any]:
    """V-1: joint PD in contact with a spring surface reaches the steady state of (5.5)."""
    from forcerig.rig.force_theory import contact_pd_steady_state

    return contact_pd_steady_state(scen)


PREDICT: dict[str, Callable[[Scenario], dict[str, Any]]] = {
    "IV-1": p_spring, "IV-2": p_damper, "IV-3": p_damper, "IV-4": p_guarded, "IV-5": p_rcc,
    "IV-6": p_compensation, "V-1": p_contact_pd, "V-2": p_force, "V-3": p_force,
    "V-4": p_force, "V-5": p_force, "V-6": p_force, "force": p_force,
}


def predict_iv_v(scen: Scenario) -> dict[str, Any]:
    """The theory's prediction for a Section IV or V scenario."""
    fn = PREDICT.get(row_of(scen))
    if fn is None:
        return {"law": scen.controller.law, "note": f"no prediction for row {row_of(scen)}"}
    return {"law": scen.controller.law, **fn(scen)}


# -- checks of one run ---------------------------------------------------------------
def check_iv_v(scen: Scenario, ss: dict[str, Any], log: Any) -> dict[str, Any]:
    """One run of a Section IV/V row held against its prediction."""
    from forcerig.rig.analysis import force_metrics

    pred = predict_iv_v(scen)
    row = row_of(scen)
    checks: list[Check] = []
    t, tip = _tips(log)
    tip0 = tip[0]
    tip_ss = np.asarray(ss["tip"])
    if row in ("IV-1", "IV-2", "IV-3"):
        key = ("tip displacement" if row == "IV-1" else "tip displacement = impulse/D_des")
        want = np.asarray(pred[key])
        checks.append(_check(f"{key}, m", _r(want), _r(tip_ss - tip0),
                             _rel(tip_ss - tip0, want), TOL_REL, "relative"))
        if row == "IV-3":  # stays where it was left: no drift back after the push
            drift = float(np.linalg.norm(tip[-1] - tip[int(len(tip) * (1 - scen.run.settle))]))
            checks.append(_check("drift after release, m", 0.0, round(drift, 7),
                                 drift / max(float(np.linalg.norm(want)), 1e-12), 0.01,
                                 "relative to the displacement"))
    elif row == "IV-4":
        fm = force_metrics(log, scen, pred["contact force, N"])
        tc = fm["first_contact_s"]
        if tc is None:
            checks.append(_verdict("contact made", "yes", "no", False))
        else:
            v = np.linalg.norm(np.diff(tip, axis=0), axis=1) / scen.run.dt
            sel = (t[1:] > tc - 0.15) & (t[1:] < tc - 0.05)
            speed = float(np.median(v[sel])) if sel.any() else math.nan
            want = pred["approach speed f_des/D_des, m/s"]
            checks.append(_check("free-space speed, m/s", round(want, 6), round(speed, 6),
                                 abs(speed - want) / want, TOL_REL, "relative"))
            f = fm["mean_force_window"]
            checks.append(_check("contact force, N", pred["contact force, N"], round(f, 4),
                                 abs(f - pred["contact force, N"]) / pred["contact force, N"],
                                 TOL_REL, "relative"))
    elif row == "IV-5":
        want = np.asarray(pred["tip displacement, m"])
        checks.append(_check("tip displacement (rotation about b), m", _r(want),
                             _r(tip_ss - tip0), _rel(tip_ss - tip0, want), 0.10, "relative"))
    elif row == "IV-6":
        want = np.asarray(pred["tip error K_p^-1 (F - F_appr), m"])
        got = tip_ss - tip0
        if scen.controller.compensation == "exact":  # "no steady error": against the PD's
            kp = scen.controller.kp_scale * np.asarray(scen.controller.kp_task)[3:]
            pd = float(np.linalg.norm(_push(scen) / kp))
            checks.append(_check("steady tip error with exact f, m", 0.0, _r(got, 6),
                                 float(np.linalg.norm(got)) / pd, 0.01,
                                 "relative to the uncompensated K_p^-1 F"))
        else:
            checks.append(_check("steady tip error K_p^-1 (F - F_appr), m", _r(want, 6),
                                 _r(got, 6), _rel(got, want), 0.10, "relative"))
    elif row == "V-1":
        th = np.asarray(pred["theta_ss (5.5)"])
        q = np.asarray(ss["q"])
        checks.append(_check("theta_ss (5.5), rad", _r(th, 6), _r(q, 6),
                             float(np.max(np.abs(q - th))), 1e-3, "rad"))
        fm = force_metrics(log, scen, pred["contact force (5.4), N"])
        f = fm["mean_force_window"]
        checks.append(_check("contact force k_c(x_ss) (5.4), N",
                             round(pred["contact force (5.4), N"], 4), round(f, 4),
                             abs(f - pred["contact force (5.4), N"]) /
                             pred["contact force (5.4), N"], TOL_REL, "relative"))
    else:  # V-2 ... V-6: the force loop
        fm = force_metrics(log, scen)
        expect = "converged" if pred.get("stable (sampled-data)") else "unstable"
        got = fm["class"]
        ok = (got == "converged") == (expect == "converged")
        checks.append(_verdict(f"force loop (sampled-data theory: {expect})", expect,
                               f"{got} (f {fm['mean_force_window']:.3g} N, swing "
                               f"{fm['swing_window']:.3g} N, {fm['contact_losses']} contact "
                               "losses)", ok))
        if got == "converged":
            checks.append(_check("steady force f -> f_des, N", scen.controller.f_des,
                                 round(fm["mean_force_window"], 4),
                                 fm["error_window"] / scen.controller.f_des, TOL_REL,
                                 "relative"))
        pred["measured"] = fm
    return {"prediction": pred, "checks": checks}


def row_iv_v(scen: Scenario, results: dict[str, dict[str, Any]]) -> list[Check]:
    """The row's claim across its variants (the bisections are in rig.force_theory)."""
    row = row_of(scen)
    if row in ("V-5", "force"):  # the paper's claims of (5.20) and (5.22)
        out = []
        for res in results.values():
            pred = res["theory"]["prediction"]
            k_f = float(pred.get("k_f", math.nan))
            cls = pred["measured"]["class"]
            if pred.get("law") == "force_integral":
                want, what = "converged", f"integral K_F = {k_f:g}: holds f_des"
            elif pred.get("law") == "force_direct":
                want = "converged" if k_f < 1 else "unstable"
                what = f"K_F = {k_f:g}: {want}"
            else:
                continue
            out.append(_verdict(what, want, cls, (cls == "converged") == (want == "converged")))
        return out
    if row == "V-4":
        out = []
        for res in results.values():
            fm = res["theory"]["prediction"]["measured"]
            out.append(_verdict("bouncing: contact breaks and remakes persistently",
                                ">= 3 contact losses", f"{fm['contact_losses']} ({fm['class']})",
                                fm["contact_losses"] >= 3))
        return out
    return []


TOL_THRESHOLD = 0.20  # measured threshold against the sampled-data prediction
ORDER_OF_MAGNITUDE = (10 ** 0.5, 10 ** 1.5)  # "about an order of magnitude"


def _predicted_threshold(scen: Scenario, variant: str) -> dict[str, float]:
    from forcerig.rig import scenario as scen_mod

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
    """Measured thresholds against the sampled-data theory (20%), and V-3's ratio."""
    out: list[Check] = []
    measured: dict[str, float] = {}
    predicted: dict[str, float] = {}
    what = ("smallest stable D_des, N s/m" if scen.bisect.key == "controller.d_des_n"
            else "largest stable K_F, 1/s")
    for name, b in bisections.items():
        if b.failure:
            out.append(_verdict(f"{name}: {what} by bisection", "a threshold", b.failure, False))
            continue
        p = _predicted_threshold(scen, "" if name == "base" else name)
        m = b.threshold
        measured[name], predicted[name] = m, p["sampled"]
        out.append(_check(f"{name}: {what} (bisection [{b.lo:.4g}, {b.hi:.4g}]; Routh-Hurwitz "
                          f"{p['continuous']:.4g}, 1-D sampled {p['1-D']:.4g})",
                          round(p["sampled"], 4), round(m, 4),
                          abs(m - p["sampled"]) / p["sampled"], TOL_THRESHOLD,
                          "relative to the sampled-data prediction"))
    if row_of(scen) == "V-3" and {"blackboard", "cardboard"} <= measured.keys():
        ratio = measured["blackboard"] / measured["cardboard"]
        pr = predicted["blackboard"] / predicted["cardboard"]
        lo, hi = ORDER_OF_MAGNITUDE
        out.append(_verdict("D_des ratio blackboard/cardboard: 'an order of magnitude'",
                            f"10 (theory, sampled: {pr:.3g})", f"{ratio:.3g}",
                            lo <= ratio <= hi))
    return out
