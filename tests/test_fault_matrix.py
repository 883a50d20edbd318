"""The fault matrix: {bus, plant, sensor, controller, orchestrator} x {SIGKILL, SIGTERM,
SIGSTOP for 3 s} x {lockstep, realtime}, each injected by PID into a ``forcerig run`` this
test started.

What every case must show:

- SIGKILL / SIGTERM: the command exits non-zero, naming the process and the signal (the
  orchestrator's own end is its exit status); it ends within GRACE of the signal plus a
  margin (the failure is seen within a second; the others get GRACE to stop);
- SIGSTOP for 3 s, then SIGCONT: the run goes on (or stops, as a watchdog says, naming
  why); nothing it sent is missing from the log or there twice, in either clock; a
  lockstep run loses no step;
- always: the log reads (recovered, and said so, if the orchestrator died before finishing
  it) and holds the run up to the fault; no process of the run is left 2 s after the end.

Each case prints one line of figures (``pytest -s tests/test_fault_matrix.py``).
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from forcerig.rig.launch.orchestrator import GRACE
from forcerig.rig.metrics.analysis import log_losses, read_log
from forcerig.rig.recording.recorder import FLUSH_PERIOD

WHO = ("bus", "plant", "sensor", "controller", "orchestrator")
HOW = ("SIGKILL", "SIGTERM", "SIGSTOP")
CLOCKS = ("lockstep", "realtime")
STOPPED_FOR = 3.0  # s between SIGSTOP and SIGCONT
MARGIN = 2.0  # s on top of the configured limits, for a loaded machine


def _args(clock: str, how: str, out: Path) -> list[str]:
    """A run long enough to be hit mid-way; one that outlasts a 3 s stop by a little."""
    if clock == "lockstep":  # III-1: a joint PD, 1 kHz, lockstep
        scen, length = ["III-1"], 4.0 if how == "SIGSTOP" else 60.0
    else:  # the demo's force loop (III-1's joint PD is not made for the wall clock)
        scen, length = ["sweep-direct", "--set", "run.clock=realtime"], (
            STOPPED_FOR + 3.0 if how == "SIGSTOP" else 60.0)
    return [*scen, "--set", f"run.duration={length}", "--out", str(out), "--no-progress"]


def _role(cmdline: str) -> str | None:
    """Which process of the rig a command line is (only ever asked of our own children)."""
    if "forcerig.bus.busproc" in cmdline:
        return "bus"
    for name in ("plant", "sensor", "controller"):
        if f" node {name} " in f"{cmdline} ":
            return name
    return None


def _wait(pred: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


@pytest.mark.slow
@pytest.mark.parametrize("clock", CLOCKS)
@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("who", WHO)
def test_fault(tmp_path: Path, family, forcerig_run, who: str, how: str, clock: str) -> None:
    before = set(family(None))
    out = tmp_path / "run.mcap"
    rig = forcerig_run(_args(clock, how, out))
    rig.wait_ready()
    time.sleep(0.5)  # the run is going
    procs = {r: pid for pid, cmd in family(rig.p.pid).items() if (r := _role(cmd))}
    assert set(procs) == {"bus", "plant", "sensor", "controller"}, procs
    pid = rig.p.pid if who == "orchestrator" else procs[who]
    sig = getattr(signal, how)
    hit, hit_wall_ns = time.monotonic(), time.time_ns()
    os.kill(pid, sig)
    if how == "SIGSTOP":
        time.sleep(STOPPED_FOR)
        os.kill(pid, signal.SIGCONT)
    budget = 120.0 if how == "SIGSTOP" else GRACE + MARGIN + 1.0
    try:
        stdout, stderr = rig.p.communicate(timeout=budget)
    except Exception:
        pytest.fail(f"the run did not end within {budget:.0f} s of {how} to the {who}")
    took = time.monotonic() - hit
    code = rig.p.returncode
    said = stdout + stderr
    assert "Traceback" not in said, said[-3000:]

    # -- how it ended --------------------------------------------------------------------
    if who == "orchestrator" and how == "SIGKILL":
        assert code == -signal.SIGKILL
    elif how == "SIGSTOP":
        # it goes on to its end and is judged (a claim the stall spoiled is NOT REPRODUCED,
        # said with exit 1; a realtime run whose plant was held up, or whose watchdog held
        # the arm, says TIMING NOT MET instead of a verdict); if it stops, a watchdog or a
        # limit said why, by name
        assert code in (0, 1), said[-2000:]  # nothing lost: see the log's checks below
        assert code == 0 or any(w in said for w in ("FAILED", "stopped early",
                                                     "NOT REPRODUCED", "TIMING NOT MET")
                                ), said[-2000:]
    else:
        assert code not in (0, None), said[-2000:]
        if who == "orchestrator":
            assert "terminated (SIGTERM)" in said, said[-2000:]
        else:
            named = "bus (Zenoh router, CAN hub)" if who == "bus" else who
            assert named in said and how in said, said[-2000:]

    # -- nothing left running, 2 s after the end ----------------------------------------
    def leftovers() -> dict[int, str]:
        return {p: c for p, c in family(None).items() if p not in before}

    gone = _wait(lambda: not leftovers(), 2.0)
    assert gone, f"left running 2 s after the end: {leftovers()}"
    if who == "orchestrator" and how == "SIGKILL":  # its nodes die with it (PDEATHSIG)
        took = time.monotonic() - hit
        assert took < 1.0 + MARGIN, f"the nodes outlived their orchestrator by {took:.2f} s"

    # -- the log reads, and holds the run up to the fault --------------------------------
    log = read_log(out)
    states = log.get("plant/state")
    assert len(states) > 50, f"{len(states)} states in the log"
    lost_s = 0.0
    if who == "orchestrator" and how == "SIGKILL":
        assert log.damage, "an unfinished log must say so"
        # the recorder puts its chunk on disk every FLUSH_PERIOD: the file ends near the kill
        lost_s = (hit_wall_ns - log.pub_ns["forcerig/plant/state"][-1]) / 1e9
        assert lost_s < FLUSH_PERIOD + 1.0, f"the log ends {lost_s:.2f} s before the kill"
    else:
        assert not log.damage, log.damage
    if how == "SIGSTOP":  # a stall loses nothing, in either clock: every message is logged
        assert "the log is incomplete" not in said, said
        lost = {t: g for t, g in log_losses(log).items() if g.lost or g.duplicates}
        assert not lost, lost
    if how == "SIGSTOP" and clock == "lockstep" and code == 0:
        n = round(float(log.scenario.run.duration) / log.scenario.run.dt)
        assert [s["step"] for s in states] == list(range(n + 1))  # no step lost
    trips = sum(1 for e in log.get("event/plant") if e["kind"] == "watchdog_trip")
    verdict = next((ln for ln in said.splitlines() if ln.startswith("verdict:")), "")
    if os.environ.get("FAULT_SAY"):
        print(said)
    print(f"\nFAULT {who:12s} {how:7s} {clock:8s}: exit {code} after {took:5.2f} s, "
          f"{len(states)} states logged"
          f"{f' (recovered, ends {lost_s:.2f} s before the kill)' if log.damage else ''}, "
          f"{trips} watchdog trips, 0 left {verdict}")
