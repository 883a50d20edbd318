"""Supervision that cannot be fooled: exit codes, and a node started on its own that
stops when its orchestrator goes. The matrix of faults (every process x SIGKILL, SIGTERM,
SIGSTOP x both clocks) is ``test_fault_matrix.py``."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from forcerig.bus.runtime.node import ORPHANED, end_within, exit_code
from forcerig.rig.launch.orchestrator import exit_cause


def test_a_signal_or_a_lost_orchestrator_is_never_a_clean_exit() -> None:
    assert exit_code(0, 0) == 0  # the run done
    assert exit_code(0, signal.SIGTERM) == 143 and exit_code(0, signal.SIGINT) == 130
    assert exit_code(0, 0, orphaned=True) == ORPHANED != 0
    assert exit_code(1, signal.SIGTERM) == 1  # an error stays an error
    assert exit_cause(-9) == "killed by SIGKILL"
    assert exit_cause(143) == "stopped by SIGTERM (exit code 143)"
    assert exit_cause(1) == "exited with code 1"


def test_end_within_ends_a_process_whose_threads_are_all_stuck() -> None:
    """The orphan's bound (``bus.runtime.node.end_within``) is the kernel's: a process whose
    threads wait on each other forever ends by SIGALRM."""
    stuck = ("import threading, signal\n"
             "from forcerig.bus.runtime.node import end_within\n"
             "lock = threading.Lock(); lock.acquire()\n"
             "end_within(1)\n"
             "threading.Thread(target=lock.acquire).start()\n"
             "lock.acquire()  # never released: only the kernel ends this\n")
    r = subprocess.run([sys.executable, "-c", stuck], capture_output=True, timeout=60)
    assert r.returncode == -signal.SIGALRM, r.stderr


def test_end_within_keeps_an_alarm_due_sooner() -> None:
    old = signal.signal(signal.SIGALRM, lambda *_: None)  # nothing of pytest's is ended
    try:
        signal.alarm(30)
        end_within(60)
        assert 0 < signal.alarm(0) <= 30  # the sooner one stays
        end_within(60)
        assert 30 < signal.alarm(0) <= 60  # none armed: this one
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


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
