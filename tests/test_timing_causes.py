"""A realtime run that misses its timing says the measured cause and the remedy.

The causes are judged from what the run measured (what each process was granted, the
host's steal and the other processes' CPU over the run), so their text is tested on a
run's result made here; a demo run as a plain user is then held to the same text.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from forcerig.rig.experiments import experiment
from forcerig.rig.launch import machine
from forcerig.rig.launch.machine import HostWindow
from forcerig.rig.launch.orchestrator import RunResult

ROOT = Path(__file__).resolve().parents[1]
SLICE = "fair, slice 100 us (no realtime priority)"
LOCKSTEP = "forcerig demo --clock lockstep --set link.command_delay=2"


def _result(steal: float, busy: float, rig: float) -> RunResult:
    return RunResult(Path("x.mcap"), True, "loopback", "tcp/127.0.0.1:1", 3.0,
                     scheduling={"plant": SLICE, "sensor": SLICE, "controller": SLICE,
                                 "recorder": "SCHED_IDLE, nice 10 (no realtime priority)"},
                     host=HostWindow(3.0, steal, busy, 2), rig_cores=rig)


@pytest.fixture
def plain_user(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(machine.Account, "current",
                        classmethod(lambda cls: cls("alice", 1000)))


def test_a_plain_users_missed_timing_names_each_cause_and_its_remedy(plain_user: None) -> None:
    text = experiment.causes_text(_result(0.05, 1.9, 1.1), LOCKSTEP)
    lines = text.splitlines()
    assert lines[0].startswith("   cause: no realtime priority; measured ")
    assert SLICE in lines[0]
    assert "`sudo ./dev realtime-setup alice` once" in lines[0] and "log in again" in lines[0]
    assert lines[1].startswith("   cause: host steal; measured steal 5.0% of CPU time")
    assert lines[2].startswith("   cause: busy machine; measured other processes used 0.80")
    assert all(f"`{LOCKSTEP}`" in line for line in lines[1:])  # the deterministic remedy
    assert "the same experiment in lockstep" in lines[-1]
    assert experiment.host_figures(_result(0.05, 1.9, 1.1)) == (
        " (host steal 5.0% of CPU time over the run; other processes 0.80 cores, the rig 1.10)")


def test_a_quiet_host_with_realtime_priority_blames_neither(plain_user: None) -> None:
    res = _result(0.0, 1.15, 1.1)
    res.scheduling = {n: "SCHED_FIFO 50" for n in ("plant", "sensor", "controller")}
    text = experiment.causes_text(res, LOCKSTEP)
    assert "cause: none of those measured" in text and "forcerig doctor" in text
    assert f"`{LOCKSTEP}`" in text


def test_the_lockstep_remedy_injects_the_delay_the_run_measured() -> None:
    from forcerig.rig import scenario

    demo = scenario.load("demo")
    assert experiment.lockstep_command(demo, 3, "demo") == (
        "forcerig demo --clock lockstep --set link.command_delay=3")
    row = scenario.load("III-1")
    assert experiment.lockstep_command(row, 0).endswith(
        " --clock lockstep --set link.command_delay=1")  # a loop has at least one sample


# a child without CAP_SYS_NICE and with RLIMIT_RTPRIO 0: a plain user's scheduling
AS_PLAIN_USER = """
import ctypes, os, resource, sys
if os.geteuid() == 0:
    assert ctypes.CDLL(None).prctl(24, 23, 0, 0, 0) == 0  # PR_CAPBSET_DROP CAP_SYS_NICE
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
os.execv(sys.executable, [sys.executable, "-m", "forcerig.rig.cli", *sys.argv[1:]])
"""


@pytest.mark.quiet
@pytest.mark.slow
@pytest.mark.rig
def test_a_demo_without_realtime_priority_says_what_it_got_and_why_it_missed(
        tmp_path: Path, no_leftovers: None) -> None:
    """Whether this machine keeps the timing or not: the header says what each process
    got, and every run that missed its timing says why and what to do."""
    r = subprocess.run([sys.executable, "-c", AS_PLAIN_USER, "demo", "--set",
                        "run.duration=0.5", "--out", str(tmp_path), "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    out = r.stdout + r.stderr
    head = re.search(r"\[rig\] scheduling: (.*)", out)
    assert head, out[-3000:]
    assert "plant: fair" in head[1] and "(no realtime priority)" in head[1]
    assert "recorder: SCHED_IDLE, nice 10" in head[1] and "SCHED_FIFO" not in head[1]
    missed = re.findall(r"timing not met in (\S+) ", out)
    assert r.returncode in (0, 1) and "Traceback" not in out, out[-3000:]
    assert (r.returncode == 1) >= bool(missed)  # a run that missed its timing is no pass
    for variant in missed:
        why = out[out.index(f"why {variant} missed its timing"):]
        assert "cause: no realtime priority" in why.splitlines()[1]
        assert "--clock lockstep --set link.command_delay=" in why
