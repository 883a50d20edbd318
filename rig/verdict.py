"""Theory against measurement: predict a run, hold its log against the prediction.

``predict`` says what the theory expects of one variant (Section III here, Sections IV
and V in ``rig/claims.py``); ``compare`` holds one run's steady state against it;
``row_checks`` judges a row's claim across its variants; ``analyse_log`` is everything
``forcerig analyse`` reports of a log, the comparison included.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from forcerig.controller import theory
from forcerig.controller.runner import build_law, controller_model
from forcerig.rig import scenario as scen_mod
from forcerig.rig.checks import Check, check, measured_bound, section_iv_v, steady_force
from forcerig.rig.scenario import Scenario

if TYPE_CHECKING:
    from forcerig.rig.analysis import Log

TOL_THETA = 1e-3  # rad, III-1: |theta - theta_ss(3.5)|


TOL_TASK = 0.02  # relative, III-2: |dx - K_p^-1 F| / |K_p^-1 F|


TOL_RATIO = 0.10  # relative, III-3..5 ratios and bounds


def predict(scen: Scenario) -> dict[str, Any]:
    """The theory's predictions for one (variant of a) scenario."""
    if section_iv_v(scen):
        from forcerig.rig.claims import predict_iv_v

        return predict_iv_v(scen)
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


def tracker_radius(scen: Scenario) -> tuple[float, int, str]:
    """(|pole| max, delay in samples, law) of the position tracker's sampled loop at q_d.

    The tracker is the scenario's Section III law, or the task PD (3.3b) that the
    Section IV and V laws ride on; linearised at q_d and sampled with the position
    loop's delay (command delay plus the state and command links' mean delays).
    """
    tracker = scen
    if scen.controller.law not in ("joint_pd", "task_pd", "hybrid"):
        tracker = scen_mod.with_overrides(
            scen, {"controller.law": "task_pd", "disturbance.kind": "none"}, "tracker")
    model = controller_model(tracker)
    law = build_law(tracker, model)
    q_d = np.asarray(tracker.controller.q_d, dtype=float)
    M, D, K = theory.linearise(model, law, q_d, np.zeros(3), "tip")
    delay = scen_mod.tracker_delay_steps(scen)
    radius = float(np.max(np.abs(theory.sampled_poles(M, D, K, scen.run.dt, delay))))
    return radius, delay, tracker.controller.law


def tracker_check(scen: Scenario) -> None:
    """Refuse, before any process starts, a position tracker that cannot be stable.

    Its loop (:func:`tracker_radius`) must have every pole inside the unit circle. (A
    force loop that is unstable on purpose, as in V-4 and V-5, is not a tracker and is
    not refused.)
    """
    from forcerig.errors import ConfigError

    radius, delay, law = tracker_radius(scen)
    if radius >= 1.0:
        raise ConfigError(
            f"the position tracker ({law}) cannot be stable: its sampled "
            f"loop at q_d has |pole| = {radius:.4f} >= 1 with {delay} "
            "sample(s) of delay; lower the gains (the wrist is light: README)",
            file=scen.source, key="controller")


def _r(v: Any, nd: int = 6) -> Any:
    return np.round(np.asarray(v, dtype=float), nd).tolist()


def compare(scen: Scenario, ss: dict[str, Any], log: Any) -> dict[str, Any]:
    """One run's steady state held against the theory's prediction."""
    if not ss:
        return {"checks": [], "note": "too short a log for a steady state"}
    if section_iv_v(scen):
        from forcerig.rig.claims import check_iv_v

        return check_iv_v(scen, ss, log)
    pred = predict(scen)
    checks: list[Check] = []
    c = scen.controller
    if scen.disturbance.kind == "sinusoid":
        b = measured_bound(log, scen.run.settle)
        p = pred["bound (3.11), linearised"]
        checks.append(check("ultimate bound |x - x_ss| (3.11), m", round(p, 7), round(b, 7),
                             abs(b - p) / p if p else math.inf, TOL_RATIO, "relative"))
        return {"prediction": pred, "checks": checks}
    q = np.asarray(ss["q"])
    if c.law == "joint_pd":
        th = np.asarray(pred["theta_ss (3.5)"])
        checks.append(check("theta_ss (3.5), rad", _r(th), _r(q),
                             float(np.max(np.abs(q - th))), TOL_THETA, "rad"))
    elif c.law == "task_pd":
        dx_p = np.asarray(pred["dx_ss (3.9b)"])
        dx_m = np.asarray(ss["tip"]) - np.asarray(pred["tip_d"])
        checks.append(check("x_ss - x_d (3.9b), m", _r(dx_p), _r(dx_m),
                             float(np.linalg.norm(dx_m - dx_p) / max(np.linalg.norm(dx_p), 1e-12)),
                             TOL_TASK, "relative"))
    else:
        e_p = pred["point_error"]
        e_m = float(np.linalg.norm(np.asarray(ss["p_dist"]) - np.asarray(pred["point_d"])))
        checks.append(check(f"|x_{scen.disturbance.point} - x_d| (3.10), m", round(e_p, 7),
                             round(e_m, 7), abs(e_m - e_p) / max(e_p, 1e-12), TOL_RATIO,
                             "relative"))
    checks.append(check("converged: spread of q over the window, rad", 0.0, ss["q_spread"],
                         ss["q_spread"], 1e-4, "rad"))
    return {"prediction": pred, "checks": checks}


# -- the claim of a row, across its variants ----------------------------------------
def _error_of(res: dict[str, Any], scen: Scenario) -> float:
    """The steady error the row's claim is about, for one variant's analysis."""
    ss = res["steady_state"]
    pred = res["theory"]["prediction"]
    if scen.disturbance.kind == "sinusoid":
        return measured_bound(res["_log"], scen.run.settle)
    if scen.controller.law == "joint_pd":
        return float(np.linalg.norm(np.asarray(ss["q"]) - np.asarray(scen.controller.q_d)))
    if scen.controller.law == "task_pd":
        return float(np.linalg.norm(np.asarray(ss["tip"]) - np.asarray(pred["tip_d"])))
    return float(np.linalg.norm(np.asarray(ss["p_dist"]) - np.asarray(pred["point_d"])))


def _pred_error_of(res: dict[str, Any], scen: Scenario) -> float:
    pred = res["theory"]["prediction"]
    if scen.disturbance.kind == "sinusoid":
        return float(pred["bound (3.11), linearised"])
    if scen.controller.law == "joint_pd":
        return float(np.linalg.norm(np.asarray(pred["theta_ss (3.5)"]) -
                                    np.asarray(scen.controller.q_d)))
    if scen.controller.law == "task_pd":
        return float(np.linalg.norm(pred["dx_ss (3.9b)"]))
    return float(pred["point_error"])


def row_checks(scen: Scenario, results: dict[str, dict[str, Any]]) -> list[Check]:
    """The claim of the row across variants: how the error scales."""
    names = list(results)
    if section_iv_v(scen):
        from forcerig.rig.claims import row_iv_v

        return row_iv_v(scen, results)
    if len(names) < 2:
        return []
    base = names[0]
    vs = {n: scen_mod.variant(scen, n) for n in names}
    e = {n: _error_of(results[n], vs[n]) for n in names}
    p = {n: _pred_error_of(results[n], vs[n]) for n in names}
    checks: list[Check] = []
    row = scen.run.id
    for n in names[1:]:
        if row.startswith("III-3"):
            k = vs[n].controller.kp_scale / vs[base].controller.kp_scale
            ratio = e[base] / e[n]
            checks.append(check(f"error ratio {base}/{n} (1/Kp: {k:g})", k, round(ratio, 4),
                                 abs(ratio - k) / k, TOL_RATIO, "relative"))
            pr = p[base] / p[n]
            checks.append(check(f"error ratio {base}/{n} vs (3.5) exactly", round(pr, 4),
                                 round(ratio, 4), abs(ratio - pr) / pr, TOL_RATIO, "relative"))
        elif row.startswith("III-4"):
            a = (np.linalg.norm(vs[n].disturbance.force) /
                 np.linalg.norm(vs[base].disturbance.force))
            ratio = e[n] / e[base]
            checks.append(check(f"bound ratio {n}/{base} (force variation x{a:g})", a,
                                 round(ratio, 4), abs(ratio - a) / a, TOL_RATIO, "relative"))
        elif row.startswith("III-5"):
            prev = names[names.index(n) - 1]
            shrink = e[n] < e[prev]
            checks.append({"quantity": f"error at the point shrinks: {prev} -> {n}",
                           "predicted": f"{p[prev]:.5f} -> {p[n]:.5f}",
                           "measured": f"{e[prev]:.5f} -> {e[n]:.5f}", "error": 0.0 if shrink
                           else 1.0, "tol": 0.0, "unit": "",
                           "verdict": "agrees" if shrink else "DISAGREES"})
        elif row.startswith("III-2"):
            dxb = np.asarray(results[base]["steady_state"]["tip"]) - np.asarray(
                results[base]["theory"]["prediction"]["tip_d"])
            dxn = np.asarray(results[n]["steady_state"]["tip"]) - np.asarray(
                results[n]["theory"]["prediction"]["tip_d"])
            rel = float(np.linalg.norm(dxn - dxb) / np.linalg.norm(dxb))
            checks.append(check(f"x_ss - x_d independent of configuration ({base} vs {n})",
                                 _r(dxb), _r(dxn), rel, TOL_TASK, "relative"))
    return checks


def analyse(path: Path) -> dict[str, Any]:
    """Everything ``forcerig analyse`` reports, as a JSON-able dict."""
    from forcerig.rig.analysis import read_log

    return analyse_log(read_log(path))


def analyse_log(log: Log) -> dict[str, Any]:
    """The analysis of a log already read."""
    # here, not at the top: predicting (``forcerig predict``) needs no log reader, MCAP or CAN
    from forcerig.rig.analysis import (
        can_check,
        force_metrics,
        latency,
        links,
        loop_delay,
        sequence_gaps,
        steady_state,
    )

    path = log.path
    scen = log.scenario
    counts = {t: len(v) for t, v in sorted(log.topics.items())}
    lost = {t: sequence_gaps(v) for t, v in sorted(log.topics.items()) if not t.startswith("can/")
            and t.split("/")[1] not in ("event", "stats", "control")}
    events = [m for t, v in log.topics.items() if "/event/" in t for m in v]
    stats = {m["node"]: {"counters": m["counters"], "values": m["values"]}
             for m in log.get("stats")}
    nominal = (scen_mod.tracker_delay_steps(scen) if scen.run.clock == "lockstep"
               else scen.link.command_delay)
    res: dict[str, Any] = {
        "file": str(path), "scenario": scen.run.id, "clock": scen.run.clock,
        "seed": scen.run.seed, "can": log.metadata.get("forcerig", {}).get("can", "?"),
        "failure": log.metadata.get("failure", {}).get("reason", ""),
        "counts": counts, "lost": lost, "latency": latency(log),
        "loop_delay": loop_delay(log, nominal), "links": links(log),
        "can_check": can_check(log),
        "steady_state": steady_state(log, scen.run.settle), "stats": stats,
        "warnings": [f"{e['node']}@{e['step']}: {e['kind']}: {e['detail']}" for e in events
                     if e["severity"] != "info"][:50],
    }
    if scen.environment.kind != "free":
        res["force"] = force_metrics(log, scen)
    res["theory"] = compare(scen, res["steady_state"], log)
    return res
