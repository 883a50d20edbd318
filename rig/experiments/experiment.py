"""An experiment of the claims table: run every variant, predict, measure, judge.

``predict_scenario`` says what the theory expects for each variant; ``run_scenario``
runs the variants through the orchestrator, holds each log against its prediction
(``rig/judging/verdict.py``, by the kinds its row names in ``rig/judging/rows.py``) and
adds the row's own claim across variants (III-3's 1/Kp ratios, III-2's independence of
configuration, ...) and across its bisections, giving a verdict per check.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from forcerig.bus.wire.schema import TRUTH
from forcerig.errors import LawError
from forcerig.rig import scenario as scen_mod
from forcerig.rig.judging.results import Analysis, Check, to_builtins
from forcerig.rig.judging.rows import row_of
from forcerig.rig.judging.timing import not_met_verdict
from forcerig.rig.judging.timing import summary as timing_summary
from forcerig.rig.judging.verdict import bisection_checks, predict, row_checks, tracker_check
from forcerig.rig.scenario import Scenario

if TYPE_CHECKING:
    from forcerig.rig.launch.setup import Setup
    from forcerig.rig.metrics.analysis import Log
    from forcerig.rig.recording.recorder import LiveSink


def predict_scenario(scen: Scenario) -> dict[str, dict[str, Any]]:
    """Predictions for every variant (or the scenario itself when it has none)."""
    if not scen.variants:
        return {"base": predict(scen)}
    return {name: predict(scen_mod.variant(scen, name)) for name in scen.variants}


#: The verdict of a report whose runs were held against no prediction at all.
NO_CHECK = "NOT JUDGED (no check was made: nothing in the runs was held against a prediction)"


@dataclass
class Report:
    """The outcome of ``forcerig run``: per variant, its checks, and the row's claim."""

    scen: Scenario
    runs: dict[str, Any] = field(default_factory=dict)  # variant -> RunResult
    analyses: dict[str, Analysis] = field(default_factory=dict)
    logs: dict[str, Log] = field(default_factory=dict)  # variant -> its log, while judged
    row: list[Check] = field(default_factory=list)
    plot: Path | None = None
    bisections: dict[str, Any] = field(default_factory=dict)

    @property
    def timing(self) -> dict[str, str]:
        """The realtime runs the theory replayed at their own timing cannot stand for, and
        why (``rig.judging.timing``): its variants' runs and its bisections' probes."""
        out = {n: a.timing for n, a in self.analyses.items() if a.timing}
        out |= {f"bisection {n}": b.timing for n, b in self.bisections.items() if b.timing}
        return out

    @property
    def judged(self) -> bool:
        """At least one check held a run against a prediction. A report without any has
        measured nothing against the paper: it must not pass for one that agrees."""
        return bool(self.all_checks())

    @property
    def ok(self) -> bool:
        """Every run finished and kept its timing, at least one check was made, and every
        check agrees."""
        checks = self.all_checks()
        return all(r.ok for r in self.runs.values()) and not any(
            b.failure for b in self.bisections.values()) and not self.timing and bool(
            checks) and all(c.agrees for c in checks)

    def all_checks(self) -> list[Check]:
        """Per-variant checks followed by the row's claim checks."""
        out = [c for a in self.analyses.values() for c in a.theory.checks]
        return out + self.row

    def text(self) -> str:
        """The side-by-side table of predicted against measured."""
        s = self.scen
        lines = [f"{s.run.id}: {s.run.title}", f"  claim: {s.run.claim}"]
        from forcerig.rig.launch.orchestrator import result_summary

        for name, r in self.runs.items():
            lines.append(f"-- {name}: " + result_summary(r).replace("\n", "\n   "))
            a = self.analyses.get(name)
            if a is None:
                continue
            lat = a.latency.get("end to end (state sent -> its command at the plant)")
            if lat is not None and lat.n:
                lines.append(f"   loop round trip p50 {lat.p50_us:.0f} us, p99 "
                             f"{lat.p99_us:.0f} us; loop delay (steps: count) "
                             f"{a.loop_delay.histogram if a.loop_delay.n else None}")
            if a.run_timing is not None and a.clock == "realtime":
                lines.append(f"   timing: {timing_summary(a.run_timing)}")
            for c in a.theory.checks:
                lines.append(_fmtcheck(c))
        if self.row:
            lines.append("-- the row's claim across variants:")
            lines += [_fmtcheck(c) for c in self.row]
        if self.plot is not None:
            lines.append(f"plot: {self.plot}")
        failed = [n for n, r in self.runs.items() if not r.ok]
        for name, why in self.timing.items():
            if name not in self.runs:  # a bisection's probe
                lines.append(f"-- {name}: timing not met: {why}")
                continue
            lines.append(f"-- {name}: timing not met: {why}{host_figures(self.runs[name])}")
            v = s if name == "base" else scen_mod.variant(s, name)
            cmd = lockstep_command(v, typical_delay(self.analyses.get(name)))
            lines.append(causes_text(self.runs[name], cmd))
        lines.append("verdict: " + ("REPRODUCED" if self.ok else
                                    f"NOT JUDGED (run {failed[0]} failed)" if failed else
                                    not_met_verdict(list(self.timing)) if self.timing else
                                    NO_CHECK if not self.judged else "NOT REPRODUCED"))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"id": self.scen.run.id, "ok": self.ok, "judged": self.judged,
                "title": self.scen.run.title,
                "claim": self.scen.run.claim, "plot": str(self.plot) if self.plot else "",
                "bisections": {k: b.to_dict() for k, b in self.bisections.items()},
                "runs": {n: {"ok": r.ok, "failure": r.failure, "out": str(r.out)}
                         for n, r in self.runs.items()},
                "checks": to_builtins(self.all_checks()),
                "row_checks": to_builtins(self.row), "timing": self.timing}


def lockstep_command(scen: Scenario, delay_steps: int, command: str = "run") -> str:
    """The command that runs the same experiment deterministically, with the loop delay a
    realtime run measured injected (``link.command_delay``, whole steps)."""
    what = "" if command == "demo" and scen.run.id == "demo" else f" {scen.source or scen.run.id}"
    if what == "" and scen.plant.arm != "puma560" and not scen.plant.urdf:
        what = f" --arm {scen.plant.arm}"  # that arm's own demo
    return (f"forcerig {command}{what} --clock lockstep "
            f"--set link.command_delay={max(delay_steps, 1)}")


def typical_delay(analysis: Analysis | None) -> int:
    """The loop delay a realtime run had most often, steps (1 when it is not known)."""
    hist = analysis.loop_delay.histogram if analysis is not None else {}
    return int(max(hist, key=lambda k: hist[k])) if hist else 1


def host_figures(res: Any) -> str:
    """The machine beside a run's overruns: the host's steal and the other processes' CPU
    over the run ("" when not measured: lockstep, or a run too short to sample)."""
    if res.host is None:
        return ""
    return (f" (host steal {res.host.steal_share:.1%} of CPU time over the run; other "
            f"processes {res.host.other_cores(res.rig_cores):.2f} cores, the rig "
            f"{res.rig_cores:.2f})")


def timing_causes(res: Any, lockstep_cmd: str) -> list[Any]:
    """The measured causes of a realtime run's missed timing, with their remedies
    (``rig.launch.machine.causes`` of what the run's ``RunResult`` holds)."""
    from forcerig.bus.timing.sched import Scheduling
    from forcerig.rig.launch import machine

    got = {}
    for node, text in res.scheduling.items():
        try:
            got[node] = Scheduling.parse(text)
        except ValueError:
            continue
    window = res.host
    return machine.causes(got, window, res.rig_cores if window is not None else None,
                          lockstep_cmd)


def causes_text(res: Any, lockstep_cmd: str, indent: str = "   ") -> str:
    """What a run that missed its timing prints: each measured cause with its remedy, and
    the run that does not depend on this machine's timing at all."""
    from forcerig.rig.launch.machine import format_causes

    return (format_causes(timing_causes(res, lockstep_cmd), indent) + f"\n{indent}or, "
            f"whatever the machine: the same experiment in lockstep, with the delay this run "
            f"measured injected: `{lockstep_cmd}`")


def _fmtcheck(c: Check) -> str:
    return (f"   {c.verdict:9s} {c.quantity}: predicted {c.predicted}, measured "
            f"{c.measured}, error {c.error:.3g} (tol {c.tol:g} {c.unit})")


def incomplete(analysis: Analysis) -> str:
    """What a run's log lacks of what its nodes say they sent ("" if nothing)."""
    lost = {t.split("/", 1)[-1]: v for t, v in analysis.lost.items() if v.lost}
    return ", ".join(f"{t}: {v.lost} of {v.sent if v.sent is not None else '?'} "
                     "missing" for t, v in sorted(lost.items()))


def run_scenario(scen: Scenario, out: Path, setup: Setup | None = None, *,
                 progress: bool = True, live: LiveSink | None = None) -> Report:
    """Run every variant of a scenario, analyse each log, judge the row's claim.

    ``setup``: how the processes of every run meet, bisection probes included
    (``rig.launch.setup.Setup``: router, prefix, CAN bus, external nodes, hosts);
    ``live``: a live viewer every run's records go to as well.
    """
    from forcerig.rig.judging.verdict import analyse_log
    from forcerig.rig.launch.inproc import launch
    from forcerig.rig.metrics.analysis import ANALYSED, read_log

    names = list(scen.variants) or ["base"]
    row_of(scen)  # a row naming a kind that does not exist is refused before anything starts
    for name in names:  # refuse what cannot work before anything starts
        tracker_check(scen if name == "base" else scen_mod.variant(scen, name))
    report = Report(scen)
    for name in names:
        v = scen if name == "base" else scen_mod.variant(scen, name)
        path = out if name == "base" else out.with_name(f"{out.stem}.{name}{out.suffix}")
        res = launch(v, path, setup, progress=progress, live=live)
        report.runs[name] = res
        if res.law_error:  # the user's law failed its contract: a bad scenario, exit 2
            raise LawError(f"{res.law_error} (the run stopped; its log: {path})",
                           law=v.controller.law)
        if not res.ok:
            break
        # the fields the analysis and the figure read (the disturbance, drawn beside)
        log = read_log(path, {**ANALYSED, TRUTH: ANALYSED[TRUTH] | {"f_dist_W"}})
        a = analyse_log(log)
        report.analyses[name], report.logs[name] = a, log
        gaps = incomplete(a)
        if gaps:  # a claim judged on part of a run would be a guess: the run failed
            report.runs[name] = dataclasses.replace(
                res, ok=False, failure=f"the log is incomplete ({gaps}): not judged")
            break
    if len(report.analyses) == len(names):
        report.row = row_checks(scen, report.analyses)
        if scen.bisect.key:
            from forcerig.rig.experiments.bisect import bisect

            targets = ([scen.bisect.variant] if scen.bisect.variant
                       else list(scen.variants) or [""])
            if progress:
                from forcerig.rig.launch.setup import probe_setup

                print("[bisect] probes on the "
                      + ("inproc transport (each one's nodes stepped in one process, bit for "
                         "bit what the rig records; --transport zenoh runs them on the rig)"
                         if probe_setup(setup, scen.run.clock).transport == "inproc"
                         else "distributed rig"),
                      flush=True)
            for v in targets:
                say = (lambda msg, v=v: print(f"[bisect {v or 'base'}] {msg}", flush=True)) \
                    if progress else None
                report.bisections[v or "base"] = bisect(scen, out, v, setup, progress=say,
                                                        live=live)
            report.row += bisection_checks(scen, report.bisections)
    if report.analyses:
        from forcerig.rig.judging.plot import plot_report

        runs = {n: (scen if n == "base" else scen_mod.variant(scen, n), report.logs[n],
                    a.theory.prediction) for n, a in report.analyses.items()}
        report.plot = plot_report(scen, runs, out.with_suffix(".png"))
    report.logs.clear()  # a log is large: the report keeps what was judged of it
    return report

