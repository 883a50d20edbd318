"""Running rigs on the command line: two on one router by their prefixes, a router that
also listens where it is told, and ``forcerig topics`` / ``forcerig echo`` on a live run.

Every process here is a child of the test, stopped by PID (``no_leftovers`` checks); the
traffic stays on loopback: the second router address is 127.0.0.2, which is loopback too.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from forcerig.bus.wire.session import free_port
from forcerig.rig.judging.verdict import analyse_log
from forcerig.rig.metrics.analysis import read_log
from forcerig.rig.recording import watch

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "forcerig.rig.cli"]
DURATION = 10.0  # s of III-1 in lockstep: long enough to settle, so the verdict is judged,
# and for the third rig refused meanwhile to start and be refused (a lockstep rig ran at
# ~1000-1500 steps/s: 1.5 s of it ended before the refused rig had started; with the CAN
# frames sent directly, not relayed, 4 s of it did too, once)
STEPS = round(DURATION / 1e-3)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture
def router() -> Iterator[str]:
    """A Zenoh router process of the test's own (the rig's bus process, no CAN hub)."""
    port = free_port()
    p = subprocess.Popen([*CLI[:1], "-m", "forcerig.bus.busproc", "--port", str(port)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None
        assert p.stdout.readline().split() == ["ZENOH", f"tcp/127.0.0.1:{port}"]
        yield f"tcp/127.0.0.1:{port}"
    finally:
        _stop(p)


def test_two_rigs_on_one_router_keep_to_their_prefixes(
        router: str, tmp_path: Path, no_leftovers: None) -> None:
    runs = {name: subprocess.Popen(
        [*CLI, "run", "III-1", "--router", router, "--prefix", name, "--set",
         f"run.duration={DURATION}", "--out", str(tmp_path / f"{name}.mcap"), "--no-progress",
         "--json"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for name in ("rig-a", "rig-b")}
    both_live = False
    try:
        # at the same time on the one router: both state files are there at once
        while not both_live and all(p.poll() is None for p in runs.values()):
            live = watch.live_rigs(tmp_path / "runs" / ".live")
            both_live = sorted(r.prefix for r in live) == ["rig-a", "rig-b"]
            if both_live:
                assert {r.endpoint for r in live} == {router}
                assert {r.router for r in live} == {"external"}
            time.sleep(0.05)
        # a third rig under a prefix in use is refused, and the rig using it goes on
        dup = subprocess.run([*CLI, "run", "III-1", "--router", router, "--prefix", "rig-a",
                              "--set", "run.duration=0.2", "--out", str(tmp_path / "dup.mcap"),
                              "--no-progress"], cwd=tmp_path, capture_output=True, text=True,
                             timeout=120)
        assert runs["rig-a"].poll() is None, "rig-a ended before the check: make it longer"
        out = {name: p.communicate(timeout=300) for name, p in runs.items()}
    finally:
        for p in runs.values():
            _stop(p)
    assert both_live
    assert dup.returncode == 1
    assert "--prefix rig-a: another rig runs under this prefix on the router" in dup.stdout
    for name, (stdout, stderr) in out.items():
        assert runs[name].returncode == 0, stderr
        assert json.loads(stdout)["ok"], stderr  # the claim judged, and reproduced
        assert f"zenoh router {router} (an outside router, not the rig's own); key prefix {name}" \
            in stderr
    assert list((tmp_path / "runs" / ".live").glob("*.json")) == []  # gone with the runs
    for name, other in (("rig-a", "rig-b"), ("rig-b", "rig-a")):
        log = read_log(tmp_path / f"{name}.mcap")
        assert log.prefix == name
        meta = log.metadata["forcerig"]
        assert (meta["prefix"], meta["router"], meta["zenoh"]) == (name, "external", router)
        topics = set(log.topics)
        assert not any(other in t or t.startswith("forcerig/") for t in topics), topics
        n = STEPS + 1
        for t in ("plant/state", "plant/truth", "controller/command", "sensor/sample"):
            assert len(log.topics[f"{name}/{t}"]) == n, t
        assert len(log.get("stats")) == 3  # its own three nodes', not the other rig's
        assert {m["node"] for m in log.get("stats")} == {"plant", "sensor", "controller"}
        assert log.get("control")  # its start and stop, and only its
        assert len(log.topics["can/loopback"]) == 2 * n  # each rig its own CAN hub
        a = analyse_log(log)
        assert all(v.lost == 0 and v.duplicates == 0 for v in a.lost.values())
        assert a.loop_delay.histogram == {"1": STEPS - 1}


def _lines(stream, into: list[str], ready: threading.Event) -> None:
    for line in stream:
        into.append(line)
        if "all nodes ready" in line:
            ready.set()
    ready.set()


def test_a_live_rig_is_listed_and_echoed_and_its_router_listens_where_told(
        tmp_path: Path, no_leftovers: None) -> None:
    port = free_port("127.0.0.2")
    also = f"tcp/127.0.0.2:{port}"
    run = subprocess.Popen(
        [*CLI, "run", "III-1", "--listen", also, "--prefix", "live-t", "--set",
         "run.duration=30", "--out", str(tmp_path / "live.mcap"), "--no-progress"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    said: list[str] = []
    ready = threading.Event()
    threading.Thread(target=_lines, args=(run.stderr, said, ready), daemon=True).start()
    try:
        assert ready.wait(180) and run.poll() is None, "".join(said)
        assert any(f"also listening on {also}" in ln for ln in said)
        (state,) = watch.live_rigs(tmp_path / "runs" / ".live")
        assert (state.pid, state.prefix, state.listen) == (run.pid, "live-t", (also,))

        # topics, by the state file
        tp = subprocess.run([*CLI, "topics", "--json"], cwd=tmp_path, capture_output=True,
                            text=True, timeout=60)
        assert tp.returncode == 0, tp.stderr
        got = json.loads(tp.stdout)
        assert (got["prefix"], got["pid"], got["scenario"]) == ("live-t", run.pid, "III-1")
        assert got["alive"] == ["controller", "orchestrator", "plant", "sensor"]
        seen = {t["key"]: t for t in got["topics"]}
        assert not any(not k.startswith("live-t/") for k in seen)
        for key, kind in (("plant/state", "forcerig.JointState"),
                          ("plant/truth", "forcerig.PlantTruth"),
                          ("controller/command", "forcerig.Command")):
            assert seen[f"live-t/{key}"]["type"] == kind
            assert seen[f"live-t/{key}"]["encoding"] == "application/json"
            assert seen[f"live-t/{key}"]["rate_hz"] > 20  # lockstep: as fast as it goes
        for node in ("plant", "sensor", "controller"):
            assert seen[f"live-t/log/{node}"]["encoding"] == (
                "application/octet-stream;forcerig.LogBatch")
        assert seen["live-t/sensor/sample"]["in_log_batches"] == ["live-t/log/sensor"]
        text = subprocess.run([*CLI, "topics"], cwd=tmp_path, capture_output=True, text=True,
                              timeout=60).stdout
        assert f"rig 'live-t' at {state.endpoint} (III-1, lockstep, pid {run.pid}" in text
        assert "live-t/sensor/sample" in text

        # echo through the other address the router listens on: it accepts a connection there
        ec = subprocess.run([*CLI, "echo", "plant/state", "--count", "3", "--connect", also,
                             "--prefix", "live-t"], cwd=tmp_path, capture_output=True,
                            text=True, timeout=60)
        assert ec.returncode == 0, ec.stderr
        msgs = [json.loads(line) for line in ec.stdout.splitlines()]
        assert len(msgs) == 3
        assert [m["seq"] for m in msgs] == list(range(msgs[0]["seq"], msgs[0]["seq"] + 3))
        assert all(m["mode"] == "run" and len(m["q"]) == 6 for m in msgs)
        assert "live-t/plant/state: 3 messages" in ec.stderr

        ec = subprocess.run([*CLI, "echo", "sensor/sample", "-n", "2", "--with-key"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert ec.returncode == 0, ec.stderr
        lines = [json.loads(line) for line in ec.stdout.splitlines()]
        assert [(ln["key"], ln["via"]) for ln in lines] == [
            ("live-t/sensor/sample", "live-t/log/sensor")] * 2
        assert lines[1]["msg"]["seq"] == lines[0]["msg"]["seq"] + 1

        # Ctrl-C ends an endless echo cleanly
        ec2 = subprocess.Popen([*CLI, "echo", "controller/command"], cwd=tmp_path,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert ec2.stdout is not None
            assert json.loads(ec2.stdout.readline())["status"] == "ok"
            ec2.send_signal(signal.SIGINT)
            _, err = ec2.communicate(timeout=30)
        finally:
            _stop(ec2)
        assert ec2.returncode == 0, err
        assert "interrupted (" in err and "Traceback" not in err
    finally:
        _stop(run)  # Ctrl-C: the run fails, and its state file goes all the same
    assert run.returncode != 0
    assert list((tmp_path / "runs" / ".live").glob("*.json")) == []
