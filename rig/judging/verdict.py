"""Theory against measurement: predict a run, hold its log against the prediction.

Each by the kinds the scenario's row names (``rig/judging/rows.py``): ``predict`` says what the
theory expects of one variant; ``compare`` holds one run's steady state against it;
``row_checks`` and ``bisection_checks`` judge a row's claim across its variants and its
bisections; ``tracker_check`` refuses a position loop that cannot be stable;
``analyse_log`` is everything ``forcerig analyse`` reports of a log, the comparison
included.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from forcerig.rig import scenario as scen_mod
from forcerig.rig.judging import timing
from forcerig.rig.judging.claims import AT_RUN_TIMING, threshold_checks
from forcerig.rig.judging.results import Analysis, Check, Comparison, RunTiming
from forcerig.rig.judging.rows import row_of
from forcerig.rig.metrics.figures import SteadyState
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
    loop's delay (command delay plus the state and command links' mean delays). On an arm
    of more than six joints the task PD leaves the self-motion's position free: those
    poles, at 1, are not counted.
    """
    delay = scen_mod.tracker_delay_steps(scen)
    radius, law = timing.tracker_radius_at(scen, delay)
    return radius, delay, law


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


def compare(scen: Scenario, ss: SteadyState | None, log: Any,
            run_timing: RunTiming | None = None) -> Comparison:
    """One run's steady state held against the theory's prediction, by its row's checks.

    A realtime run's force loop is held against the theory at its own timing (its
    replay, ``rig.judging.timing``): ``AT_RUN_TIMING`` in the prediction says its class.
    """
    if ss is None:
        return Comparison(note="too short a log for a steady state")
    pred = predict(scen)
    r = run_timing.replay if run_timing is not None and run_timing.clock == "realtime" \
        else None
    if r is not None and r.cls:
        pred[AT_RUN_TIMING] = r.cls
        pred["spectral radius at the run's timing"] = r.radius
    checks = [c for measure in row_of(scen).measure for c in measure(scen, pred, ss, log)]
    return Comparison(prediction=pred, checks=checks)


def row_checks(scen: Scenario, results: dict[str, Analysis]) -> list[Check]:
    """The claim of the row across its variants (III-3's 1/K_p ratios, V-5's K_F < 1, ...)."""
    return [c for across in row_of(scen).across for c in across(scen, results)]


def bisection_checks(scen: Scenario, bisections: dict[str, Any]) -> list[Check]:
    """Every measured threshold against the sampled-data theory, then the row's claims
    across its bisections (V-3's order of magnitude)."""
    return threshold_checks(scen, bisections) + [
        c for across in row_of(scen).bisection for c in across(scen, bisections)]


def analyse(path: Path) -> Analysis:
    """Everything ``forcerig analyse`` reports of the log at ``path``."""
    from forcerig.rig.metrics.analysis import ANALYSED, read_log

    return analyse_log(read_log(path, ANALYSED))


def analyse_log(log: Log) -> Analysis:
    """The analysis of a log already read."""
    # here, not at the top: predicting (``forcerig predict``) needs no log reader, MCAP or CAN
    from forcerig.rig.metrics.analysis import (
        can_check,
        force_metrics,
        latency,
        links,
        log_losses,
        loop_delay,
        steady_state,
        waiting,
    )

    scen = log.scenario
    nominal = (scen_mod.tracker_delay_steps(scen) if scen.run.clock == "lockstep"
               else scen.link.command_delay)
    ss = steady_state(log, scen.run.settle)
    run_timing = timing.judge(log, scen)
    return Analysis(
        file=str(log.path), scenario=scen.run.id, clock=scen.run.clock, seed=scen.run.seed,
        prefix=log.prefix, can=log.metadata.get("forcerig", {}).get("can", "?"),
        failure=log.metadata.get("failure", {}).get("reason", ""),
        damage=log.damage, read=log.read,
        counts={t: len(v) for t, v in sorted(log.topics.items())},
        lost=log_losses(log), latency=latency(log), waiting=waiting(log),
        loop_delay=loop_delay(log, nominal),
        links=links(log), can_check=can_check(log), steady_state=ss, stats=log.stats(),
        timing=run_timing.not_met,  # "" = the replay stands for the run (or lockstep)
        run_timing=run_timing,
        warnings=[f"{e.node}@{e.step}: {e.kind}: {e.detail}" for e in log.events()
                  if e.severity != "info"][:50],
        force=force_metrics(log, scen) if scen.environment.kind != "free" else None,
        theory=compare(scen, ss, log, run_timing))


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def format_analysis(res: Analysis) -> str:
    """The analysis as text for a terminal."""
    lines = [f"{res.file}: scenario {res.scenario} ({res.clock}, seed {res.seed}, "
             f"CAN {res.can})"]
    if res.damage:
        lines.append(f"  DAMAGED LOG: {res.damage}; recovered {res.read} messages "
                     "(forcerig recover LOG writes a finished copy)")
    if res.failure:
        lines.append(f"  RUN FAILED: {res.failure}")
    head = res.prefix + "/"
    lines.append("  messages: " + ", ".join(f"{k.removeprefix(head)}={v}"
                                             for k, v in res.counts.items()))
    lost = {k: v for k, v in res.lost.items() if v.lost or v.duplicates}
    unknown = sorted(k.removeprefix(head) for k, v in res.lost.items() if v.sent is None)
    lines.append("  lost/duplicate: " + (", ".join(
        f"{k}: {v.lost}/{v.duplicates}" + (f" (sent {v.sent})" if v.sent is not None else "")
        for k, v in lost.items()) or "none") + (
        f"; held against the senders' counts except {', '.join(unknown)} (no final stats: "
        "only gaps are seen)" if unknown else "; held against the senders' counts"
        if res.lost else ""))
    lines.append("  latency per hop, p50 / p99 / max, us -- in flight: sent -> arrived in "
                 "the receiving process; waiting: arrived -> used by its loop:")
    for hop, h in res.latency.items():
        if h.n:
            w = res.waiting.get(hop)
            lines.append(f"    {hop:55s} {h.p50_us:8.0f} {h.p99_us:8.0f} "
                         f"{h.max_us:8.0f}   (n={h.n})")
            if w is not None and w.n:
                lines.append(f"    {'  waiting for the loop':55s} {w.p50_us:8.0f} "
                             f"{w.p99_us:8.0f} {w.max_us:8.0f}   (n={w.n})")
    if res.run_timing is not None:
        lines.append("  timing: " + timing.summary(res.run_timing))
        if res.clock == "realtime":
            lines.append("  " + timing.verdict_line(res.run_timing))
    ld = res.loop_delay
    if ld.n:
        lines.append(f"  loop delay (steps: count): {ld.histogram}; late (> {ld.nominal}): "
                     f"{ld.late} = {100 * ld.late_fraction:.2f}%")
    lk = res.links
    if any(lk.impairments.values()):
        imps = {k: v for k, v in lk.impairments.items() if v}
        lines.append(f"  impairments (seed {lk.seed}): {imps}")
    if lk.links:
        lines.append(f"  links: {lk.links}")
    if lk.receivers:
        lines.append(f"  receivers reusing old data: {lk.receivers}")
    cc = res.can_check
    if cc.frames:
        bad = {k: v for k, v in cc.decoder.items() if k not in ("frames", "samples") and v}
        lines.append(f"  CAN: {cc.frames} frames, {cc.samples_decoded} samples decoded "
                     f"with the DBC; decoder counters {bad or 'clean'}")
        if cc.sensor_frames_sent is not None:
            miss = cc.missing_from_log
            lines.append(f"    the sensor sent {cc.sensor_frames_sent} frames; "
                         f"{cc.sensor_frames_recorded} are in the log"
                         + (f": {miss} MISSING from the log" if miss else ", none missing"))
        bl = cc.bus_load
        if bl is not None:
            lines.append(f"    bus load at {bl.bitrate / 1e3:g} kbit/s: "
                         f"{100 * bl.load_min:.1f}-{100 * bl.load_max:.1f}% "
                         f"({bl.frames_per_s:.0f} frames/s; estimated from the log)")
        if cc.measured_minus_true_std is not None:
            lines.append(f"    measured - true wrench: mean {_fmt(cc.measured_minus_true_mean)}"
                         f", std {_fmt(cc.measured_minus_true_std)}")
    for node, st in res.stats.items():
        c = {k: v for k, v in st.counters.items() if v}
        lines.append(f"  {node}: {c}")
    for w in res.warnings[:10]:
        lines.append(f"  warning: {w}")
    fm = res.force
    if fm is not None:
        lines.append(f"  force on the surface: {fm.cls}; mean "
                     f"{_fmt(fm.mean_force_window)} N (f_des {_fmt(fm.f_des)}), "
                     f"swing {_fmt(fm.swing_window)} N, "
                     f"{fm.contact_losses} contact losses, settling "
                     f"{_fmt(fm.settling_time_s)} s"
                     + (f", oscillation {fm.oscillation_hz:.3g} Hz"
                        if fm.oscillation_hz is not None else ""))
    lines.append("  theory vs measured:" + (f" {res.theory.note}" if res.theory.note else ""))
    for c in res.theory.checks:
        lines.append(f"    {c.quantity:38s} predicted {_fmt(c.predicted)}  "
                     f"measured {_fmt(c.measured)}  error {_fmt(c.error)}"
                     f" (tol {_fmt(c.tol)}) {c.verdict}")
    return "\n".join(lines)
