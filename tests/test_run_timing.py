"""A realtime run is judged at its own timing (``rig.judging.timing``): the theory replays
the delays the run had, and TIMING NOT MET is left only where the replay cannot stand for
the run -- (a) its class is not the claim's, (b) the run was not realtime, (c) the
watchdog held the arm or nothing was applied.

The replay's oracles: a constant delay replays to the fixed-delay theory's spectral
radius, for every model; a lockstep run whose command link delays and jitters each
message by the impairment model's own draw replays exactly as that sequence does.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from forcerig.bus.links.linkrx import make_impairer
from forcerig.rig import scenario
from forcerig.rig.judging import timing
from forcerig.rig.judging.results import Replayed, RunTiming
from forcerig.rig.metrics.analysis import ANALYSED, force_metrics, read_log

ROOT = Path(__file__).resolve().parent.parent


def _timing(**kw: object) -> RunTiming:
    """A realtime run's timing that the replay stands for, with ``kw`` changed."""
    base: dict[str, object] = {
        "clock": "realtime", "steps": 3001, "applied": 2999, "claim": "converged",
        "replay": Replayed(model="m", radius=0.8, cls="converged")}
    return RunTiming(**(base | kw))  # type: ignore[arg-type]


# -- the verdict's reasons ----------------------------------------------------------------
def test_lockstep_has_no_timing_to_meet() -> None:
    t = _timing(clock="lockstep", overruns=500, watchdog_spells=3,
                replay=Replayed(model="m", radius=1.2, cls="unstable"))
    assert timing.not_met(t, 3.0) == []


def test_overruns_and_a_few_slips_are_timing_quality_not_a_veto() -> None:
    """Today's envelope said TIMING NOT MET past 3 overruns in 3001 steps; a run with 54 of
    them, 10 slips and 30 ms of lag (the worst a plain user's demo had) is a realtime run
    whose timing the replay reads."""
    assert timing.not_met(_timing(overruns=54, clock_slips=10, lag_ms=30.0), 3.0) == []


def test_a_replayed_class_that_is_not_the_claim_is_a_not_met_a() -> None:
    why = timing.not_met(_timing(replay=Replayed(model="1-D", radius=1.02, cls="unstable")),
                         3.0)
    assert len(why) == 1 and why[0].startswith("(a) the theory at this run's timing says "
                                                "unstable (|z| 1.020, 1-D), the claim converged")


def test_a_plant_far_behind_the_wall_clock_is_not_a_realtime_run_b() -> None:
    lag = timing.MAX_LAG_SHARE * 3000.0 + 1.0
    (why,) = timing.not_met(_timing(lag_ms=lag), 3.0)
    assert why.startswith("(b) not a realtime run: the plant ended 301 ms behind")
    late = int(timing.MAX_LATE_SHARE * 3001) + 1
    (why,) = timing.not_met(_timing(overruns=late), 3.0)
    assert why.startswith("(b)") and f"{late} of 3001 steps woke late" in why
    assert timing.not_met(_timing(overruns=late - 1, lag_ms=lag - 2.0), 3.0) == []


def test_the_watchdog_or_no_command_is_a_not_met_c() -> None:
    (why,) = timing.not_met(_timing(watchdog_spells=2, stale_steps=40), 3.0)
    assert why == "(c) the watchdog held the arm 2 time(s), 40 step(s) of them on stale commands"
    (why,) = timing.not_met(_timing(applied=0, replay=None), 3.0)
    assert why == "(c) no command was applied"


def test_a_law_of_the_users_own_has_no_claim_to_miss() -> None:
    assert timing.not_met(_timing(claim="", replay=None), 3.0) == []


# -- the replay against the fixed-delay theory ----------------------------------------------
DEMO = "scenarios/demo.toml"
CASES = [  # (scenario, overrides): every model the replay has
    (DEMO, {"controller.k_f": 0.5}),  # 1-D (5.20) on a rigid table: |K_F|^(1/(d+1))
    (DEMO, {"controller.k_f": 1.5}),
    (DEMO, {"controller.law": "force_integral", "controller.k_f": 400.0}),  # (5.22)
    (DEMO, {"controller.law": "force_impedance", "controller.d_des_n": 500.0}),  # (5.13)
    ("V-2", {}),  # the whole arm on a spring surface
    ("III-1", {}),  # the position tracker
]


@pytest.mark.parametrize(("name", "over"), CASES)
@pytest.mark.parametrize("delay", [1, 2, 4])
def test_a_constant_delay_replays_to_the_spectral_radius(name: str, over: dict[str, object],
                                                         delay: int) -> None:
    s = scenario.load(name, over)
    loop = timing.loop_of(s)
    assert loop is not None
    P = np.zeros((3001, loop.size))
    P[: delay + 2] = 1.0  # an initial error in every state
    r = timing.replay(loop, timing.constant(3000, delay), P, 0)
    want = timing.fixed_radius(s, delay)
    assert r.radius == pytest.approx(want, rel=2e-3)
    assert r.cls == ("converged" if want < 1 else "unstable")


def test_the_integral_law_is_stable_at_one_sample_and_not_at_five() -> None:
    """The gain the (a) run below uses: 2 sin(pi/(4d+2)) > K_F dt = 0.4 only for d <= 3."""
    s = scenario.load(DEMO, {"controller.law": "force_integral", "controller.k_f": 400.0})
    assert timing.claim_class(s) == "converged"
    assert timing.fixed_radius(s, 1) < 1 < timing.fixed_radius(s, 5)


def test_a_burst_of_late_commands_leaves_direct_feedback_below_one_converged() -> None:
    """(5.20) with K_F < 1 converges at any delay: 40 steps of commands 30 samples old, as
    a stalled controller gives, do not change its class; K_F > 1 diverges whatever."""
    seq = timing.constant(3000, 1)
    applied = seq.applied.copy()
    applied[1000:1040] = 970  # the plant goes on applying the command of state 970
    stalled = timing.Sequence(applied, seq.held, seq.cmd_state, seq.cmd_sample, seq.cmd_law)
    for k_f, cls in ((0.5, "converged"), (1.5, "unstable")):
        loop = timing.loop_of(scenario.load(DEMO, {"controller.k_f": k_f}))
        assert loop is not None
        P = np.ones((3001, 1))
        assert timing.replay(loop, stalled, P, 0).cls == cls


# -- the lockstep oracle --------------------------------------------------------------------
def _oracle_sequence(log_seq: timing.Sequence, scen: scenario.Scenario) -> np.ndarray:
    """What the plant applied, by the command link's own draws: command i (state i) can be
    used from step i + command_delay + its delay in whole steps, and each step applies the
    newest one that can (``bus.links.linkrx``'s lockstep end)."""
    imp = make_impairer(scen.link.impairments["command"], scen.run.seed, "command")
    n = log_seq.steps
    usable = np.array([i + scen.link.command_delay
                       + (imp.fate_steps(i, scen.run.dt)[0] if i else 0) for i in range(n)])
    applied = np.full(n, -1)
    newest = -1
    for k in range(n):
        got = np.flatnonzero(usable[: k + 1] <= k)
        if got.size:
            newest = max(newest, int(got.max()))
        applied[k] = newest
    return applied


def test_a_lockstep_run_with_jitter_replays_as_its_injected_delays(tmp_path: Path) -> None:
    """Direct feedback (5.20), K_F = 0.5, the commands delayed 2 ms +- 3 ms (uniform
    jitter) in lockstep: the log's timing is the impairment model's sequence step for step,
    its replay is that sequence's, and the run's measured class is the replay's."""
    from forcerig.rig.launch.inproc import launch
    from forcerig.rig.launch.setup import Setup

    s = scenario.load(DEMO, {"run.clock": "lockstep", "run.duration": 2.0,
                             "controller.k_f": 0.5, "sensor.noise_force": 0.0,
                             "link.command": {"delay": 0.002, "jitter": 0.003}})
    out = tmp_path / "oracle.mcap"
    assert launch(s, out, Setup(transport="inproc"), progress=False).ok
    log = read_log(out, ANALYSED)
    seq = timing.sequence(log)
    expect = _oracle_sequence(seq, s)
    ran = ~seq.held & (seq.applied >= 0)
    assert ran.sum() > 1900
    # the log's commands are the controller's, one a state: its place is its state
    assert np.array_equal(seq.cmd_state[seq.applied[ran]], expect[ran])
    ages = seq.ages()[0]
    assert ages.min() <= 3 and ages.max() >= 4  # the jitter is there
    loop = timing.loop_of(s)
    assert loop is not None
    P = timing.measured_states(s, log, loop, seq.steps)
    start = timing.law_start(s, log)
    mine = timing.Sequence(np.where(ran, expect, -1), seq.held, np.arange(len(seq.cmd_state)),
                           seq.cmd_sample, seq.cmd_law)
    r_log, r_model = timing.replay(loop, seq, P, start), timing.replay(loop, mine, P, start)
    assert r_log.radius == pytest.approx(r_model.radius, rel=1e-9)
    t = timing.judge(log, s)
    assert t.replay is not None and t.replay.cls == "converged" == t.claim
    assert force_metrics(log, s).cls == "converged"
    assert timing.not_met(t, s.run.duration) == []


def test_the_replay_of_a_log_says_its_model_and_growth(tmp_path: Path) -> None:
    """``judge`` of a lockstep demo run: the 1-D loop's replay, its ages, its cost."""
    from forcerig.rig.launch.inproc import launch
    from forcerig.rig.launch.setup import Setup

    s = scenario.load(DEMO, {"run.clock": "lockstep", "run.duration": 1.0,
                             "controller.k_f": 1.5})
    out = tmp_path / "d.mcap"
    assert launch(s, out, Setup(transport="inproc"), progress=False).ok
    t = timing.judge(read_log(out, ANALYSED), s)
    assert t.state_age == {"1": t.applied} and t.ft_age == {"1": t.applied}
    assert t.replay is not None and t.replay.model == "1-D force loop (5.20) (Section V)"
    assert t.replay.cls == "unstable" and t.claim == "unstable"
    assert t.replay.radius == pytest.approx(math.sqrt(1.5), rel=2e-2)
    assert "replayed unstable" in timing.summary(t)


# -- realtime: stalls planted in contact, and a delay that changes the theory --------------
#: (who, s) SIGSTOPs in contact: the plant's several ms (each an overrun and a clock slip),
#: the controller's tens of ms, under the 50 ms watchdog by 25 ms and more (a loaded
#: machine's own hiccups on top stay inside it)
STALLS = (("plant", 0.005), ("controller", 0.015), ("plant", 0.008), ("plant", 0.006),
          ("controller", 0.025), ("plant", 0.007), ("plant", 0.005), ("controller", 0.020),
          ("plant", 0.008))


def _stall(pid: int, seconds: float) -> None:
    os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(pid, signal.SIGCONT)


def _role(cmdline: str) -> str | None:
    for name in ("plant", "controller"):
        if f" node {name} " in f"{cmdline} ":
            return name
    return None


@pytest.mark.quiet
@pytest.mark.slow
def test_realtime_demo_with_stalls_in_contact_is_judged_at_its_timing(tmp_path: Path,
                                                                       family) -> None:
    """All three laws of the demo, realtime, the plant SIGSTOPped for 5-8 ms six times and
    the controller for 15-25 ms three times while the tool presses on the table: twice the
    old envelope's overruns (0.1% of the steps) and more, the replay at the run's timing
    predicts each measured class, and the verdict agrees."""
    cmd = [sys.executable, "-m", "forcerig.rig.cli", "demo", "--json", "--no-progress",
           "--out", str(tmp_path), "--set", "run.duration=2.5"]
    stdout = (tmp_path / "demo.json").open("w")
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=stdout, stderr=subprocess.PIPE, text=True)
    planted: list[str] = []

    def plant_stalls() -> None:
        assert p.stderr is not None
        for line in p.stderr:
            if "all nodes ready" not in line:
                continue
            t0 = time.monotonic()
            procs = {}
            while len(procs) < 2 and time.monotonic() < t0 + 2:
                procs = {r: pid for pid, c in family(p.pid).items() if (r := _role(c))}
            at = 0.47  # the tool touches the table at ~0.42 s
            for who, secs in STALLS:
                time.sleep(max(0.0, t0 + at - time.monotonic()))
                if p.poll() is None and who in procs:
                    try:
                        _stall(procs[who], secs)
                        planted.append(who)
                    except ProcessLookupError:
                        pass  # that run has ended (the diverging one stops early)
                at += 0.05

    th = threading.Thread(target=plant_stalls, daemon=True)
    th.start()
    try:
        p.wait(timeout=180)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        stdout.close()
    th.join(5)
    res = json.loads((tmp_path / "demo.json").read_text())
    rows = {r["variant"]: r for r in res["rows"]}
    assert set(rows) == {"direct_kf_0.5", "direct_kf_1.5", "integral_kf_20"}, res
    assert planted.count("plant") >= 12 and planted.count("controller") >= 6, planted
    for name, r in rows.items():
        assert not r["timing"], (name, r["timing"])  # the replay stands for every run
        assert r["sampled"] == r["paper"], (name, r)  # ... and says the paper's class
        assert r["ok"], (name, r)  # the measured class is the replay's: agrees
    # what was planted is there: a converged run's overruns, and its late commands
    for name in ("direct_kf_0.5", "integral_kf_20"):
        r = rows[name]
        assert r["overruns"] >= 6, (name, r)  # the old envelope: 2 in 2501 steps
        ft = max(int(k.rstrip("+")) for k in r["ft_age"])
        assert ft >= 12, (name, r["ft_age"])
    assert p.returncode == 0


@pytest.mark.quiet
@pytest.mark.slow
def test_a_delay_that_changes_the_theory_says_a(tmp_path: Path) -> None:
    """Integral feedback (5.22) with K_F = 400 /s holds f_des at one sample of delay and not
    at five. A realtime run with 4 ms added on the command link gives the loop ~5: the
    replayed theory says unstable where the claim says converged, so the run says (a):
    TIMING NOT MET, never REPRODUCED and never that the paper is wrong."""
    scen = tmp_path / "integral400.toml"
    text = (ROOT / DEMO).read_text().split("[variants")[0]
    scen.write_text(text.replace('law = "force_direct"', 'law = "force_integral"')
                    .replace("k_f = 0.5", "k_f = 400.0")
                    .replace("switch_force = 15.0", "switch_force = 0.5")
                    .replace("duration = 3.0", "duration = 1.5"))
    p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "demo", str(scen),
                        "--out", str(tmp_path), "--no-progress", "--link",
                        "command.delay=4ms"], cwd=ROOT, capture_output=True, text=True,
                       timeout=180)
    text = p.stdout
    assert p.returncode != 0, text
    row = next(line for line in text.splitlines() if line.startswith("integral (5.22)"))
    assert row.endswith("TIMING NOT MET") and "unstable" in row, text
    assert "(a) the theory at this run's timing says unstable" in text
    assert "the claim converged" in text
    last = text.strip().splitlines()[-1]
    assert last.startswith("verdict: TIMING NOT MET") and "REPRODUCED" not in last
    assert "DISAGREES" not in text


@pytest.mark.quiet
@pytest.mark.slow
def test_a_busy_core_never_gives_a_wrong_verdict(tmp_path: Path) -> None:
    """A realtime demo with one core kept busy (a spinner of normal priority, this test's
    own child, stopped by PID): each run agrees, or says TIMING NOT MET with its reason
    (a), (b) or (c); none DISAGREES."""
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "demo", "--json",
                            "--no-progress", "--out", str(tmp_path), "--set",
                            "run.duration=2"], cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
    finally:
        spinner.kill()
        spinner.wait()
    res = json.loads(p.stdout)
    assert not res["failed"] and len(res["rows"]) == 3, res
    for r in res["rows"]:
        if r["timing"]:
            assert all(why[:3] in ("(a)", "(b)", "(c)") for why in r["timing"].split("; "))
        else:
            assert r["ok"], r  # judged, and right
