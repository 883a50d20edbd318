"""Theory against measurement: predict a run, hold its log against the prediction.

Each by the kinds the scenario's row names (``rig/judging/rows.py``): ``predict`` says what the
theory expects of one variant; ``compare`` holds one run's steady state against it;
``row_checks`` and ``bisection_checks`` judge a row's claim across its variants and its
bisections; ``tracker_check`` refuses a position loop that cannot be stable;
``analyse_log`` is everything ``forcerig analyse`` reports of a log, the comparison
included.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from forcerig.bus import schema
from forcerig.controller import theory
from forcerig.controller.paper_laws import build_law
from forcerig.controller.runner import controller_model
from forcerig.rig import scenario as scen_mod
from forcerig.rig.judging.checks import Check
from forcerig.rig.judging.claims import threshold_checks
from forcerig.rig.judging.rows import row_of
from forcerig.rig.scenario import Scenario

if TYPE_CHECKING:
    from forcerig.rig.metrics.analysis import Log

def predict(scen: Scenario) -> dict[str, Any]:
    """The theory's predictions for one (variant of a) scenario: its row's prediction."""
    return {"law": scen.controller.law, **row_of(scen).predict(scen)}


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
    not refused; nor is a law of the user's own, which need not ride on this tracker.)
    """
    from forcerig.controller.config import PAPER_LAWS
    from forcerig.errors import ConfigError

    if scen.controller.law not in PAPER_LAWS:
        return  # a user's law need not ride on the paper's tracker: its theory and its run say
    radius, delay, law = tracker_radius(scen)
    if radius >= 1.0:
        raise ConfigError(
            f"the position tracker ({law}) cannot be stable: its sampled "
            f"loop at q_d has |pole| = {radius:.4f} >= 1 with {delay} "
            "sample(s) of delay; lower the gains (the wrist is light: docs/run-and-impair.md)",
            file=scen.source, key="controller")


def compare(scen: Scenario, ss: dict[str, Any], log: Any) -> dict[str, Any]:
    """One run's steady state held against the theory's prediction, by its row's checks."""
    if not ss:
        return {"checks": [], "note": "too short a log for a steady state"}
    pred = predict(scen)
    checks = [c for measure in row_of(scen).measure for c in measure(scen, pred, ss, log)]
    return {"prediction": pred, "checks": checks}


def row_checks(scen: Scenario, results: dict[str, dict[str, Any]]) -> list[Check]:
    """The claim of the row across its variants (III-3's 1/K_p ratios, V-5's K_F < 1, ...)."""
    return [c for across in row_of(scen).across for c in across(scen, results)]


def bisection_checks(scen: Scenario, bisections: dict[str, Any]) -> list[Check]:
    """Every measured threshold against the sampled-data theory, then the row's claims
    across its bisections (V-3's order of magnitude)."""
    return threshold_checks(scen, bisections) + [
        c for across in row_of(scen).bisection for c in across(scen, bisections)]


def analyse(path: Path) -> dict[str, Any]:
    """Everything ``forcerig analyse`` reports, as a JSON-able dict."""
    from forcerig.rig.metrics.analysis import read_log

    return analyse_log(read_log(path))


def analyse_log(log: Log) -> dict[str, Any]:
    """The analysis of a log already read."""
    # here, not at the top: predicting (``forcerig predict``) needs no log reader, MCAP or CAN
    from forcerig.rig.metrics.analysis import (
        can_check,
        force_metrics,
        latency,
        links,
        log_losses,
        log_timing,
        loop_delay,
        steady_state,
    )

    path = log.path
    scen = log.scenario
    counts = {t: len(v) for t, v in sorted(log.topics.items())}
    events = log.events()
    stats = {m["node"]: {"counters": m["counters"], "values": m["values"]}
             for m in log.get(schema.STATS)}
    lost = log_losses(log)
    nominal = (scen_mod.tracker_delay_steps(scen) if scen.run.clock == "lockstep"
               else scen.link.command_delay)
    res: dict[str, Any] = {
        "file": str(path), "scenario": scen.run.id, "clock": scen.run.clock,
        "seed": scen.run.seed, "prefix": log.prefix,
        "can": log.metadata.get("forcerig", {}).get("can", "?"),
        "failure": log.metadata.get("failure", {}).get("reason", ""),
        "damage": log.damage, "read": log.read,
        "counts": counts, "lost": lost, "latency": latency(log),
        "loop_delay": loop_delay(log, nominal), "links": links(log),
        "can_check": can_check(log),
        "steady_state": steady_state(log, scen.run.settle), "stats": stats,
        "timing": log_timing(log),  # "" = met (or lockstep): the run measured the law
        "warnings": [f"{e['node']}@{e['step']}: {e['kind']}: {e['detail']}" for e in events
                     if e["severity"] != "info"][:50],
    }
    if scen.environment.kind != "free":
        res["force"] = force_metrics(log, scen)
    res["theory"] = compare(scen, res["steady_state"], log)
    return res
