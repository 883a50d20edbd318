"""The fork server (``rig.cli.forkserver``, ``rig.launch.forks``): a forked node is the
process ``subprocess.Popen`` would have started -- this process's child, its own process
group, its command line, its log, its exit code -- and a run through it records what a
run of fresh interpreters records. The fault matrix (``tests/test_fault_matrix.py``)
kills, stops and SIGTERMs forked nodes; this file holds the rest."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from forcerig.rig import scenario
from forcerig.rig.launch import forks
from forcerig.rig.launch.orchestrator import Orchestrator
from forcerig.rig.metrics.analysis import read_log

pytestmark = pytest.mark.slow

#: A node command that fails at once, before it needs a rig: its config file is missing.
BAD = ["node", "plant", "--connect", "tcp/127.0.0.1:9", "--config-json", "missing.json"]


def _ppid_pgid(pid: int) -> tuple[int, int]:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return int(f[1]), int(f[2])


def test_a_forked_node_is_what_popen_starts(tmp_path: Path, no_leftovers: None) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cwd = str(tmp_path)
    log = tmp_path / "plant.log"
    title = " ".join([sys.executable, "-m", "forcerig.rig.cli", *BAD])
    node = forks.server(env, cwd).spawn(BAD, env, cwd, log, title)
    # this process's child, in a process group of its own, the command line it was given
    ppid, pgid = _ppid_pgid(node.pid)
    assert (ppid, pgid) == (os.getpid(), node.pid)
    assert open(f"/proc/{node.pid}/cmdline").read().replace("\0", " ").strip() == title
    # and the interpreter's name, which its threads inherit (the benches look for it)
    assert open(f"/proc/{node.pid}/comm").read().strip() == Path(sys.executable).name[:15]
    code = node.wait(60)
    fresh = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", *BAD], cwd=cwd,
                           capture_output=True, text=True, timeout=60)
    assert code == fresh.returncode == 2
    assert log.read_text() == fresh.stderr + fresh.stdout  # said the same, into its log
    assert "missing.json" in log.read_text()


def test_a_killed_forked_node_reads_as_killed(tmp_path: Path, no_leftovers: None) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # a node waiting for a rig that never comes: `node plant` on a port nothing listens on
    cfg = tmp_path / "cfg.json"
    cfg.write_text(scenario.load("III-1").to_json())
    argv = ["node", "plant", "--connect", "tcp/127.0.0.1:9", "--config-json", str(cfg)]
    node = forks.server(env, str(tmp_path)).spawn(argv, env, str(tmp_path),
                                                  tmp_path / "p.log", "node plant")
    time.sleep(0.5)
    assert node.poll() is None
    node.kill()
    assert node.wait(30) == -signal.SIGKILL
    node.kill()  # once gone, never signalled again (its PID may be another's)


def test_another_start_gets_another_server_and_the_first_ends(tmp_path: Path,
                                                             no_leftovers: None) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    a = forks.server(env, str(tmp_path))
    assert forks.server(dict(env), str(tmp_path)) is a  # the same start: the same server
    b = forks.server({**env, "PYTHONHASHSEED": "7"}, str(tmp_path))  # read at start
    assert b is not a and not a.alive()
    assert forks.server_pids() == [b.proc.pid]


def test_the_server_goes_with_the_process_that_started_it(tmp_path: Path) -> None:
    code = ("import os, sys, time\n"
            "from forcerig.rig.launch import forks\n"
            "forks.warm_up()\n"
            "print(forks.server_pids()[0], flush=True)\n"
            "time.sleep(600)\n")
    p = subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path, stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout is not None
    pid = int(p.stdout.readline())
    p.kill()  # SIGKILL: no atexit; the kernel closes its end of the server's stdin
    p.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except OSError:
            break
        if state == "Z":  # handed to this session (a subreaper): ours to reap
            os.waitpid(pid, 0)
            break
        time.sleep(0.1)
    else:
        os.kill(pid, signal.SIGKILL)  # ours: it outlived its parent
        pytest.fail(f"the fork server {pid} outlived the process that started it")


@pytest.mark.parametrize("clock", ["lockstep"])
def test_a_run_of_forked_nodes_records_what_fresh_interpreters_record(
        clock: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        no_leftovers: None) -> None:
    scen = scenario.load("V-3", {"run.duration": 0.4, "run.clock": clock})
    got = {}
    for server in ("1", "0"):
        monkeypatch.setenv(forks.ENV, server)
        out = tmp_path / f"fs{server}.mcap"
        res = Orchestrator(scen, out, progress=False).run()
        assert res.ok, res.failure
        log = read_log(out)
        got[server] = [(m["step"], m["q"], m["dq"], m["tau"]) for m in log.get("plant/state")]
        assert len(got[server]) == scen.n_steps + 1
    assert got["1"] == got["0"]
