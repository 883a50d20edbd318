"""Every realtime run is judged by the same module (``rig.judging.timing``), not only the
demo's: a run the replay at its own timing cannot stand for says TIMING NOT MET instead of
a verdict, in ``forcerig run`` (its report), ``paper`` (its table) and ``analyse`` (its
text); ``tests/test_run_timing.py`` holds the replay and its reasons."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

from forcerig.rig import scenario
from forcerig.rig.experiments import paper
from forcerig.rig.experiments.experiment import Report
from forcerig.rig.judging.results import RunTiming
from forcerig.rig.judging.timing import not_met

RT = scenario.load("III-1", {"run.clock": "realtime"})


def test_the_arm_held_is_counted_in_spells_not_in_steps() -> None:
    """A stale spell of 40 steps, then a silence the watchdog catches: the arm was held
    twice (the plant's gate counts a spell as it starts, and every stale step apart)."""
    from collections import Counter

    from forcerig.plant.gate import HOLD_NONE, Gate

    @dataclass(frozen=True)
    class Cmd:
        step: int

    gate: Gate[Cmd] = Gate(dt=0.001, watchdog_s=0.05, stale_s=0.01)
    counters: Counter[str] = Counter()
    held, ms = HOLD_NONE, 1_000_000
    for k in range(100):  # a command of step 0 applied, then stale from step 11 to 50
        cmd = Cmd(0 if k <= 50 else k - 1)
        _, held, _ = gate.admit(k, k * ms, cmd, k * ms, held, counters)
    for k in range(100, 200):  # then nothing arrives after 99 ms: the watchdog holds
        _, held, _ = gate.admit(k, k * ms, Cmd(k - 1), 99 * ms, held, counters)
    assert counters["commands_stale"] == 40
    t = RunTiming(clock="realtime", steps=200, applied=160,
                  watchdog_spells=counters["watchdog_trips"],
                  stale_steps=counters["commands_stale"])
    assert not_met(t, 0.2) == [
        "(c) the watchdog held the arm 2 time(s), 40 step(s) of them on stale commands"]


def _report(timing: str) -> Report:
    """A finished realtime run whose one check agrees, with the given timing verdict."""
    from forcerig.rig.judging.results import Analysis, Check, Comparison
    from forcerig.rig.metrics.figures import CanCheck, LinkReport, LoopDelay

    check = Check(verdict="agrees", quantity="theta_ss", predicted=1.0, measured=1.0,
                  error=0.0, tol=0.01, unit="rad")
    rep = Report(RT)
    rep.runs["base"] = SimpleNamespace(ok=True, failure="", out=Path("x.mcap"), wall_s=1.0,
                                       scheduling={}, host=None, rig_cores=None)
    rep.analyses["base"] = Analysis(
        file="x.mcap", scenario=RT.run.id, clock="realtime", seed=1, prefix="forcerig",
        can="?", failure="", damage="", read=0, counts={}, lost={}, latency={},
        loop_delay=LoopDelay(), links=LinkReport(), can_check=CanCheck(), steady_state=None,
        stats={}, timing=timing, warnings=[], theory=Comparison(checks=[check]))
    return rep


def test_a_report_whose_run_kept_time_is_judged(monkeypatch) -> None:
    import forcerig.rig.launch.orchestrator as orch

    monkeypatch.setattr(orch, "result_summary", lambda r: "ok")
    rep = _report("")
    assert rep.ok and rep.timing == {}
    assert rep.text().splitlines()[-1] == "verdict: REPRODUCED"


def test_a_report_whose_run_did_not_keep_time_is_not_a_verdict(monkeypatch) -> None:
    import forcerig.rig.launch.orchestrator as orch

    monkeypatch.setattr(orch, "result_summary", lambda r: "ok")
    rep = _report("(c) the watchdog held the arm 1 time(s)")
    assert not rep.ok  # not REPRODUCED, though its check agrees
    text = rep.text()
    assert "-- base: timing not met: (c) the watchdog held the arm 1 time(s)" in text
    assert text.splitlines()[-1].startswith("verdict: TIMING NOT MET in base: ")
    assert "REPRODUCED" not in text.splitlines()[-1]
    d = rep.to_dict()
    assert d["timing"] == {"base": "(c) the watchdog held the arm 1 time(s)"} and not d["ok"]


def test_the_paper_table_says_timing_not_met_rather_than_disagrees() -> None:
    rows = [{"id": "III-1", "ok": False, "timing": {"base": "9 overruns in 3000 steps"},
             "row_checks": [], "checks": []},
            {"id": "III-2", "ok": False, "timing": {}, "row_checks": [], "judged": True,
             "checks": [{"quantity": "q", "predicted": 1, "measured": 2, "error": 1,
                         "tol": 0.1, "unit": "rad", "verdict": "DISAGREES"}]}]
    lines = paper.table(rows).splitlines()
    assert lines[2].endswith("| TIMING NOT MET") and lines[3].endswith("| DISAGREES")
    md = paper.markdown(rows, Path("."))
    assert "**TIMING NOT MET** (base: 9 overruns in 3000 steps)" in md


def test_a_report_with_no_check_is_not_judged_and_fails(monkeypatch) -> None:
    """``all()`` of no checks is True: a row whose runs yield no check would pass for one
    that agrees. It says NOT JUDGED instead, and is not ok (so the command exits 1)."""
    import forcerig.rig.launch.orchestrator as orch

    monkeypatch.setattr(orch, "result_summary", lambda r: "ok")
    rep = _report("")
    rep.analyses["base"].theory.checks.clear()
    assert not rep.judged and not rep.ok
    assert rep.text().splitlines()[-1].startswith("verdict: NOT JUDGED (no check was made")
    d = rep.to_dict()
    assert not d["ok"] and not d["judged"]
    line = paper.table([d]).splitlines()[2]
    assert line.endswith("| NOT JUDGED")
    assert "**NOT JUDGED**" in paper.markdown([d], Path("."))
