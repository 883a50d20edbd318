"""Across hosts (``--hosts netns``, rig/launch/hosts.py): the plant and the controller on network
namespaces of their own, joined by veth links; docs/hosts.md's two-machine recipe as written.

Root only (the namespaces and links are the tests' own, made for each run and gone after
it); skipped where namespaces cannot be made.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from forcerig.bus.runtime.node import ORPHAN_EXIT, SIGNAL_POLL
from forcerig.errors import ConfigError
from forcerig.rig import scenario
from forcerig.rig.launch.hosts import Hosts, Netem, check_possible, parse_netem_arg
from forcerig.rig.launch.orchestrator import Orchestrator
from forcerig.rig.launch.setup import Setup
from forcerig.rig.metrics.analysis import log_losses, read_log

ROOT = Path(__file__).resolve().parent.parent


def _possible() -> str:
    try:
        check_possible()
    except ConfigError as exc:
        return str(exc)
    if subprocess.run(["unshare", "--net", "true"], capture_output=True).returncode != 0:
        return "unshare --net does not work here"
    return ""


needs_netns = pytest.mark.skipif(bool(_possible()), reason=_possible() or "possible")

PER_STEP = ("plant/state", "plant/truth", "controller/command", "sensor/sample")


def _values(path: Path) -> dict[str, Any]:
    """Every recorded value of a run but the wall-clock stamps (``*_ns``, ``channel``)."""
    log = read_log(path)
    out: dict[str, Any] = {t: [{k: v for k, v in m.items() if not k.endswith("_ns")}
                               for m in log.get(t)] for t in PER_STEP}
    can = next(t for t in log.topics if t.startswith("can/"))
    out["can"] = [(f["arbitration_id"], f["dlc"], f["data"]) for f in log.topics[can]]
    return out


def _gaps(log: Any) -> dict[str, Any]:
    """What the senders sent and the log lacks or holds twice (none: {})."""
    return {t: g for t, g in log_losses(log).items() if g.lost or g.duplicates}


def _links_of(tag: str) -> bool:
    return (Path("/sys/class/net") / tag).exists()


def _procs_in(inodes: set[int]) -> list[int]:
    """PIDs of the processes in any of these network namespaces."""
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if os.stat(f"/proc/{d}/ns/net").st_ino in inodes:
                    pids.append(int(d))
            except OSError:
                pass
    return pids


def _long_run(out: Path, recorder_host: str = "rig") -> subprocess.Popen[str]:
    """``forcerig run`` across hosts, realtime for 30 s (to be stopped by the test, by PID);
    its stderr is the run's output."""
    return subprocess.Popen([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1",
                             "--hosts", "netns", "--clock", "realtime", "--set",
                             "run.duration=30", "--out", str(out), "--no-progress",
                             "--recorder-host", recorder_host],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _namespaces_once_ready(p: subprocess.Popen[str]) -> set[int]:
    """The plant's and the controller's network namespaces (inodes) that a ``_long_run``
    says it made, read from its output until its nodes are ready."""
    assert p.stderr is not None
    inodes: set[int] = set()
    for line in p.stderr:
        if "hosts on the LAN" in line:
            inodes = {int(x) for x in re.findall(r"net:\[(\d+)\]", line)}
            inodes.discard(os.stat("/proc/self/ns/net").st_ino)  # the rig host: ours
        if "all nodes ready" in line:
            return inodes
    raise AssertionError(f"the run ended before it started (exit {p.wait()})")


@pytest.fixture(scope="module")
def loopback_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The lockstep run on loopback that the runs across hosts are held against."""
    path = tmp_path_factory.mktemp("loopback") / "lo.mcap"
    res = Orchestrator(scenario.load("III-1"), path, progress=False).run()
    assert res.ok, res.failure
    return _values(path)


@pytest.mark.slow
@needs_netns
@pytest.mark.parametrize("router_host", ["rig", "plant", "controller"])
def test_lockstep_across_hosts_records_bit_identical_values(
        tmp_path: Path, loopback_run: dict[str, Any], router_host: str,
        no_leftovers: None) -> None:
    orch = Orchestrator(scenario.load("III-1"), tmp_path / "h.mcap",
                        Setup(hosts="netns", router_host=router_host), progress=False)
    res = orch.run()
    assert res.ok, res.failure
    assert orch.net is not None and not _links_of(orch.net.tag)  # the LAN went with the run
    got = _values(tmp_path / "h.mcap")
    for key, values in loopback_run.items():
        assert len(got[key]) == len(values) > 0, key
        assert got[key] == values, f"{key} differs across hosts"
    topo = json.loads(read_log(tmp_path / "h.mcap").metadata["hosts"]["topology"])
    assert topo["kind"] == "netns" and topo["router_host"] == router_host
    assert topo["nodes"] == {"plant": "plant", "sensor": "controller",
                             "controller": "controller"}
    hosts = topo["hosts"]
    assert len({h["address"] for h in hosts.values()}) == 3
    assert len({h["netns"] for h in hosts.values()}) == 3  # three network stacks
    assert res.endpoint.startswith(f"tcp/{hosts[router_host]['address']}:")
    assert res.can_spec.startswith(("loopback:127.0.0.1:", "socketcan:"))


@pytest.mark.slow
@needs_netns
@pytest.mark.parametrize("recorder_host", ["plant", "controller"])
def test_the_recorder_on_another_host_records_what_loopback_does(
        tmp_path: Path, loopback_run: dict[str, Any], recorder_host: str,
        no_leftovers: None) -> None:
    """``--recorder-host``: the orchestrator, and its recorder, run on that host."""
    p = subprocess.Popen([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1",
                          "--hosts", "netns", "--recorder-host", recorder_host,
                          "--out", str(tmp_path / "r.mcap"), "--no-progress"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, out + err
    assert f"recorder on {recorder_host}" in err and "verdict: REPRODUCED" in out
    assert not _links_of(f"fr{p.pid % 100000}")
    assert _values(tmp_path / "r.mcap") == loopback_run
    topo = json.loads(read_log(tmp_path / "r.mcap").metadata["hosts"]["topology"])
    assert topo["recorder_host"] == recorder_host
    r = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1", "--hosts",
                        "netns", "--recorder-host", recorder_host, "--foxglove"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "out of reach" in r.stderr


@pytest.mark.slow
@needs_netns
def test_realtime_run_across_hosts_is_whole(tmp_path: Path, no_leftovers: None) -> None:
    """The realtime rig across hosts runs and records everything (its timing is the
    machine's: not asserted; on a saturated machine the plant's watchdog may stop it
    early, which is a run that ended, not a failure)."""
    s = scenario.load("III-1", {"run.clock": "realtime", "run.duration": 2.0})
    res = Orchestrator(s, tmp_path / "rt.mcap", Setup(hosts="netns"), progress=False).run()
    assert res.ok, res.failure
    log = read_log(tmp_path / "rt.mcap")
    assert not _gaps(log), _gaps(log)  # every message each node says it sent, once
    steps = [m["step"] for m in log.get("plant/state")]
    assert steps == list(range(len(steps))) and steps  # the plant may stop at its limits
    assert json.loads(log.metadata["hosts"]["topology"])["kind"] == "netns"


@pytest.mark.slow
@needs_netns
@pytest.mark.parametrize("recorder_host", ["rig", "plant"])
def test_a_killed_run_leaves_no_namespace_link_or_process(
        tmp_path: Path, recorder_host: str, no_leftovers: None) -> None:
    """SIGKILL to ``forcerig run --hosts netns``; with the recorder on the plant's host,
    to the process that holds the hosts while the orchestrator runs on that host."""
    p = _long_run(tmp_path / "k.mcap", recorder_host)
    try:
        inodes = _namespaces_once_ready(p)
        tag = f"fr{p.pid % 100000}"
        assert len(inodes) == 2 and _links_of(tag) and _procs_in(inodes)
        time.sleep(1.0)  # running
        p.kill()  # SIGKILL: nothing of the orchestrator runs after this
        p.wait()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    deadline = time.monotonic() + 15
    while (_links_of(tag) or _procs_in(inodes)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _links_of(tag), f"the link {tag} outlived the killed run"
    assert not _procs_in(inodes), "processes outlived the killed run in its namespaces"


@pytest.mark.slow
@needs_netns
def test_nodes_that_missed_the_routers_goodbye_end_within_the_orphans_bound(
        tmp_path: Path, no_leftovers: None) -> None:
    """SIGKILL to the orchestrator while its nodes are held (SIGSTOP), so the LAN is gone
    before the router's TCP goodbye reaches them: their sessions' links are dead, not
    closed. A node then ends on the parent-death signal within ``ORPHAN_EXIT`` (it leaves
    its session to the kernel), where Zenoh's close of the dead link took 10-14 s here and
    more than 15 s on a loaded machine (a CI run's failure of the test above)."""
    p = _long_run(tmp_path / "o.mcap")
    nodes: list[int] = []
    try:
        inodes = _namespaces_once_ready(p)
        nodes = [q for q in _procs_in(inodes)
                 if b" node " in Path(f"/proc/{q}/cmdline").read_bytes().replace(b"\0", b" ")]
        assert len(nodes) == 3, nodes
        for q in nodes:
            os.kill(q, signal.SIGSTOP)  # they are this run's: the test started it
        p.kill()
        p.wait()
        tag = f"fr{p.pid % 100000}"
        deadline = time.monotonic() + 10
        while _links_of(tag) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _links_of(tag)  # the LAN is gone: nothing the router says reaches them
    finally:
        for q in nodes:
            with contextlib.suppress(ProcessLookupError):
                os.kill(q, signal.SIGCONT)
        if p.poll() is None:
            p.kill()
            p.wait()
    bound = ORPHAN_EXIT + 2 * SIGNAL_POLL + 2.0  # + the node's own wake-up, and a margin
    t0 = time.monotonic()
    while _procs_in(inodes) and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    took = time.monotonic() - t0
    assert not _procs_in(inodes), "processes outlived the killed run in its namespaces"
    assert took <= bound, f"the orphaned nodes took {took:.1f} s to end (bound {bound:g} s)"


def _recipe() -> list[str]:
    """The two-machine recipe of docs/hosts.md: its command lines, as written."""
    text = (ROOT / "docs" / "hosts.md").read_text()
    block = text.split("<!-- two-machine recipe -->", 1)[1].split("```sh", 1)[1]
    lines = [ln.split("#", 1)[0].strip() for ln in block.split("```", 1)[0].splitlines()]
    return [ln for ln in lines if ln]


@pytest.mark.slow
@needs_netns
def test_the_two_machine_recipe_works_as_written(tmp_path: Path, no_leftovers: None) -> None:
    run_line, node_line = _recipe()
    assert run_line.startswith("forcerig run ") and node_line.startswith("forcerig node plant")
    forcerig = str(Path(sys.executable).with_name("forcerig"))
    with Hosts() as net:
        addr = net.address("controller")  # the controller's box; the plant on its own

        def argv(line: str) -> list[str]:
            return [forcerig, *line.replace("ADDR", addr).split()[1:]]

        rig = subprocess.Popen(net.command("controller", [*argv(run_line), "--no-progress",
                                                          "--out", str(tmp_path / "r.mcap")]),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               cwd=tmp_path)
        plant: subprocess.Popen[str] | None = None
        try:
            assert rig.stdout is not None
            said = []
            for line in rig.stdout:
                said.append(line)
                if "waiting for external node(s) plant" in line:
                    assert f"--connect tcp/{addr}:7448 --can " in line, line
                    assert "--allow-remote" in line and "--scenario III-1" in line, line
                    plant = subprocess.Popen(net.command("plant", argv(node_line)),
                                             stdout=subprocess.PIPE,
                                             stderr=subprocess.STDOUT, text=True)
                    break
            assert plant is not None, "".join(said)
            out = "".join(said) + rig.communicate(timeout=180)[0]
            plant_out = plant.communicate(timeout=30)[0]
        finally:
            for proc in (rig, plant):
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait()
        assert rig.returncode == 0, out
        assert plant.returncode == 0, plant_out
        assert "verdict: REPRODUCED" in out
        assert "3 direct Zenoh links" in out  # the plant linked directly, not relayed
        log = read_log(tmp_path / "r.mcap")
        assert len(log.get("plant/state")) == 3001 and not _gaps(log)


def test_netem_options_are_parsed_into_tc_and_refused_with_reasons() -> None:
    n = parse_netem_arg("plant.delay=20ms")
    n = parse_netem_arg("plant.jitter=2ms:normal", n)
    n = parse_netem_arg("controller.loss=1%", n)
    assert n["plant"] == Netem(delay=0.02, jitter=0.002, jitter_dist="normal")
    assert n["plant"].tc_args() == ["netem", "delay", "20ms", "2ms", "distribution", "normal"]
    assert n["controller"].tc_args() == ["netem", "delay", "0ms", "loss", "1%"]
    assert Netem(delay=0.005, jitter=0.001).tc_args() == ["netem", "delay", "5ms", "1ms"]
    for bad, why in (("rig.delay=2ms", "HOST plant or controller"),
                     ("plant.reorder=0.1", "FIELD one of delay, jitter, loss"),
                     ("plant.delay", "HOST.FIELD=VALUE"),
                     ("plant.delay=2 parsecs", "plant.delay"),
                     ("plant.jitter=1ms:pareto", "allowed with netem: uniform, normal")):
        with pytest.raises(ConfigError, match=re.escape(why)):
            parse_netem_arg(bad)
    r = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1",
                        "--netem", "plant.delay=2ms"], capture_output=True, text=True)
    assert r.returncode != 0 and "--netem: only with --hosts netns" in r.stderr


@needs_netns
def test_hosts_refuses_what_does_not_apply(tmp_path: Path) -> None:
    s = scenario.load("III-1")
    # below the CLI an error names the setting (option.NAME); the CLI says its flag
    for kw, name in (({"router": "tcp/127.0.0.1:7447"}, "option.router"),
                     ({"listen": ("tcp/127.0.0.2:7448",)}, "option.listen"),
                     ({"external": ("plant",)}, "option.external")):
        with pytest.raises(ConfigError, match=re.escape(name)):
            Orchestrator(s, tmp_path / "x.mcap", Setup(hosts="netns", **kw))
    with pytest.raises(ConfigError, match="allowed: netns"):
        Orchestrator(s, tmp_path / "x.mcap", Setup(hosts="docker"))
    with pytest.raises(ConfigError, match="allowed: rig, plant, controller"):
        Hosts("switch")
    r = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1",
                        "--router-host", "plant"], capture_output=True, text=True)
    assert r.returncode != 0 and "only with --hosts netns" in r.stderr
    r = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1",
                        "--recorder-host", "plant"], capture_output=True, text=True)
    assert r.returncode != 0 and "--recorder-host plant: only with --hosts netns" in r.stderr


@pytest.mark.slow
@needs_netns
def test_a_crashed_node_across_hosts_stops_the_run_and_the_hosts_go(
        tmp_path: Path, no_leftovers: None) -> None:
    """The plant killed on its host: the run stops non-zero, says so, and its namespaces
    and links go all the same."""
    import threading

    s = scenario.load("III-1", {"run.clock": "realtime", "run.duration": 30.0})
    orch = Orchestrator(s, tmp_path / "f.mcap", Setup(hosts="netns"), progress=False)
    box: list[Any] = []
    t = threading.Thread(target=lambda: box.append(orch.run()))
    t.start()
    deadline = time.monotonic() + 120
    while "plant" not in orch.children or orch.net is None or not orch.net.hosts:
        assert time.monotonic() < deadline and t.is_alive()
        time.sleep(0.05)
    time.sleep(3.0)
    os.kill(orch.children["plant"].pid, signal.SIGKILL)  # by its PID: ours
    t.join(120)
    res = box[0]
    assert not res.ok and "plant" in res.failure and "SIGKILL" in res.failure, res.failure
    assert not _links_of(orch.net.tag)
    assert read_log(tmp_path / "f.mcap").metadata["failure"]["reason"] == res.failure


@pytest.mark.slow
@needs_netns
def test_sigterm_to_a_run_across_hosts_removes_them(tmp_path: Path) -> None:
    """SIGTERM to the run: it ends non-zero and leaves no link."""
    p = _long_run(tmp_path / "t.mcap")
    try:
        assert p.stderr is not None
        for line in p.stderr:
            if "all nodes ready" in line:
                break
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=60) != 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert not _links_of(f"fr{p.pid % 100000}")
    assert "terminated" in read_log(tmp_path / "t.mcap").metadata["failure"]["reason"]


@pytest.mark.slow
@needs_netns
def test_netem_on_a_hosts_link_or_a_clear_refusal(tmp_path: Path, no_leftovers: None) -> None:
    """Where the kernel has netem, a lockstep run with netem on the plant's link runs and
    its log says what was put on the link (lockstep waits for every message, so the
    values are still the loopback run's); where it has none (this host's kernel), the run
    fails saying so, with its log and without a link left behind."""
    s = scenario.load("III-1", {"run.duration": 0.3})
    orch = Orchestrator(s, tmp_path / "n.mcap", Setup(hosts="netns", netem={
        "plant": Netem(delay=0.002, jitter=0.0005, jitter_dist="normal")}), progress=False)
    res = orch.run()
    assert orch.net is not None and not _links_of(orch.net.tag)
    log = read_log(tmp_path / "n.mcap")
    if res.ok:
        topo = json.loads(log.metadata["hosts"]["topology"])
        assert topo["netem"]["plant"]["tc"] == "netem delay 2ms 0.5ms distribution normal"
        assert len(log.get("plant/state")) == s.n_steps + 1
    else:
        assert "no netem (sch_netem)" in res.failure, res.failure
        assert log.metadata["failure"]["reason"] == res.failure
