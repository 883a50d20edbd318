"""Supervision that cannot be fooled: a node, the bus or the orchestrator ending at any
moment, by any signal, stops the run with the process's name and the cause, and leaves
nothing running. Faults are injected by PID into processes the test started."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import pytest

from forcerig.bus.node import ORPHANED, exit_code
from forcerig.rig import scenario
from forcerig.rig.analysis import read_log
from forcerig.rig.orchestrator import Orchestrator, exit_cause

LONG = {"run.duration": 60.0, "disturbance.kind": "constant"}


def test_a_signal_or_a_lost_orchestrator_is_never_a_clean_exit() -> None:
    assert exit_code(0, 0) == 0  # the run done
    assert exit_code(0, signal.SIGTERM) == 143 and exit_code(0, signal.SIGINT) == 130
    assert exit_code(0, 0, orphaned=True) == ORPHANED != 0
    assert exit_code(1, signal.SIGTERM) == 1  # an error stays an error
    assert exit_cause(-9) == "killed by SIGKILL"
    assert exit_cause(143) == "stopped by SIGTERM (exit code 143)"
    assert exit_cause(1) == "exited with code 1"


def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _run_in_thread(orch: Orchestrator) -> tuple[threading.Thread, dict]:
    box: dict = {}
    t = threading.Thread(target=lambda: box.update(r=orch.run()), daemon=True)
    t.start()
    return t, box


@pytest.mark.slow
@pytest.mark.parametrize("who, sig, clock", [
    ("plant", signal.SIGTERM, "lockstep"), ("sensor", signal.SIGTERM, "lockstep"),
    ("controller", signal.SIGTERM, "lockstep"), ("bus", signal.SIGKILL, "lockstep"),
    ("controller", signal.SIGTERM, "realtime"), ("sensor", signal.SIGKILL, "realtime"),
    ("bus", signal.SIGTERM, "realtime")])
def test_a_process_that_ends_early_fails_the_run_naming_it_and_the_signal(
        tmp_path: Path, no_leftovers: None, who: str, sig: signal.Signals, clock: str) -> None:
    out = tmp_path / "run.mcap"
    # realtime: the demo's force loop, made for the wall clock (III-1's joint PD is not)
    scen = (scenario.load("III-1", LONG) if clock == "lockstep" else
            scenario.load("sweep-direct", {"run.duration": 60.0, "run.clock": "realtime"}))
    orch = Orchestrator(scen, out, progress=False)
    t, box = _run_in_thread(orch)
    _wait(lambda: orch.alive >= {"plant", "sensor", "controller"} and orch.hub is not None,
          120, "the nodes")
    time.sleep(0.5)
    proc = orch.hub if who == "bus" else orch.children[who]
    assert proc is not None
    hit = time.monotonic()
    proc.send_signal(sig)
    t.join(30)
    assert not t.is_alive(), "the run did not stop"
    res = box["r"]
    assert not res.ok and who in res.failure and sig.name in res.failure, res.failure
    # seen within a second of the signal; then up to GRACE (3 s) to stop the others
    assert time.monotonic() - hit < 1.0 + 3.0 + 2.0
    log = read_log(out)
    assert log.metadata["failure"]["reason"] == res.failure
    assert len(log.get("plant/state")) > 50


@pytest.mark.slow
def test_killing_the_orchestrator_stops_every_node_it_started(
        tmp_path: Path, no_leftovers: None, family, forcerig_run) -> None:
    rig = forcerig_run(["III-1", "--set", "run.duration=60", "--out",
                        str(tmp_path / "run.mcap"), "--no-progress"])
    rig.wait_ready()
    kids = family(rig.p.pid)  # bus, plant, sensor, controller (and their helpers)
    assert len(kids) >= 4, kids
    rig.p.kill()  # SIGKILL: nothing of the orchestrator runs after this
    rig.p.wait()
    t0 = time.monotonic()
    _wait(lambda: not (set(family(None)) & set(kids)), 10, "the orphans to stop")
    took = time.monotonic() - t0
    print(f"every node of a SIGKILLed orchestrator gone after {took:.2f} s")
    assert took < 3.0  # the parent-death signal; a node stops in well under a second


@pytest.mark.slow
def test_a_node_on_its_own_stops_when_the_orchestrators_token_goes(
        tmp_path: Path, no_leftovers: None, forcerig_run) -> None:
    rig = forcerig_run(["III-1", "--set", "run.duration=60", "--external", "sensor", "--out",
                        str(tmp_path / "ext.mcap"), "--no-progress"])
    # as on another host: started by hand, so no parent-death signal, only the token
    rig.wait_ready(["--scenario", "III-1", "--set", "run.duration=60"])
    node = rig.node
    assert node is not None, "the orchestrator did not say how to start the node"
    time.sleep(0.5)
    rig.p.kill()
    rig.p.wait()
    t0 = time.monotonic()
    code = node.wait(timeout=30)
    took = time.monotonic() - t0
    text = node.stdout.read() if node.stdout else ""
    assert code == ORPHANED, text
    assert "orchestrator went away" in text
    print(f"an external node stopped {took:.2f} s after its orchestrator was killed")
    assert took < 5.0


@pytest.mark.slow
def test_a_node_stopped_for_3_s_in_lockstep_is_waited_for_and_the_run_ends_well(
        tmp_path: Path, no_leftovers: None) -> None:
    # lockstep: the plant waits for each command up to plant.lockstep_timeout (5 s)
    out = tmp_path / "run.mcap"
    orch = Orchestrator(scenario.load("III-1", {"run.duration": 2.0}), out, progress=False)
    t, box = _run_in_thread(orch)
    _wait(lambda: orch.alive >= {"plant", "sensor", "controller"}, 120, "the nodes")
    time.sleep(0.3)
    ctl = orch.children["controller"]
    ctl.send_signal(signal.SIGSTOP)
    time.sleep(3.0)
    ctl.send_signal(signal.SIGCONT)
    t.join(120)
    assert not t.is_alive()
    res = box["r"]
    assert res.ok, res.failure
    assert len(read_log(out).get("plant/state")) == 2001
