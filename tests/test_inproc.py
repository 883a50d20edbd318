"""The inproc transport: a lockstep run's nodes stepped in one process record what the
distributed rig records, bit for bit, and what cannot be inproc is refused.

The identity test runs a handful of rows both ways (with delays, loss, jitter, the CAN
link's delay and the F/T path) and compares ``bench/lockstep_hash.py``'s fingerprints:
every message with its wall-clock stamps left out. The bench holds all 17 rows.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest

from forcerig.bus.can.canbus import open_can, resolve_can_spec
from forcerig.bus.runtime.inproc import Hub, InprocCanBus, InprocRuntime
from forcerig.bus.wire import schema
from forcerig.errors import ConfigError
from forcerig.rig import scenario as scen_mod
from forcerig.rig.launch.inproc import InprocRun
from forcerig.rig.launch.setup import Setup, probe_setup
from forcerig.rig.metrics.analysis import read_log

ROOT = Path(__file__).resolve().parents[1]


def _hash_bench() -> Any:
    spec = importlib.util.spec_from_file_location("bench_lockstep_hash",
                                                  ROOT / "bench" / "lockstep_hash.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(row: str, transport: str, out: Path, *sets: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "forcerig.rig.cli", "run", row, "--clock", "lockstep",
         "--no-progress", "--transport", transport, "--out", str(out), "--set", "bisect.key=",
         *(w for kv in sets for w in ("--set", kv))],
        cwd=ROOT, capture_output=True, text=True, timeout=600)


#: (row, its overrides): delay and jitter on the command link, loss and reordering on the
#: state link, delay and loss on the CAN link, a delayed F/T sample, a delay of 0 steps;
#: and the counters that show the impairments acted
CASES = [
    ("III-1", ("run.duration=0.4", "link.command_delay=1", "link.command.delay=1ms",
               "link.command.jitter=0.5ms", "link.state.loss=0.05", "link.state.reorder=0.05"),
     ("command_reused", "state_lost", "state_reused")),
    ("V-3", ("run.duration=0.6", "link.can.delay=2ms", "link.can.loss=0.05",
             "link.ft_delay=1", "link.truth.loss=0.02"), ("can_lost", "truth_lost")),
    ("IV-1", ("run.duration=0.4", "link.command_delay=0"), ()),
]


@pytest.mark.slow
@pytest.mark.parametrize(("row", "sets", "acted"), CASES, ids=[c[0] for c in CASES])
def test_inproc_records_what_the_rig_records_bit_for_bit(
        tmp_path: Path, row: str, sets: tuple[str, ...], acted: tuple[str, ...]) -> None:
    bench = _hash_bench()
    prints = {}
    for transport in ("zenoh", "inproc"):
        out = tmp_path / transport / f"{row}.mcap"
        p = _run(row, transport, out, *sets)
        logs = sorted(out.parent.glob(f"{row}*.mcap"))
        assert logs, p.stdout + p.stderr
        prints[transport] = {lg.name: bench.fingerprint(lg) for lg in logs}
    assert set(prints["zenoh"]) == set(prints["inproc"])
    for name, fp in prints["zenoh"].items():
        other = prints["inproc"][name]
        assert fp["topics"] == other["topics"], name
        assert {"can", "forcerig/plant/state", "forcerig/controller/command"} <= set(fp["topics"])
    first = sorted(prints["zenoh"])[0]
    meta = {t: read_log(tmp_path / t / first).metadata["forcerig"]["transport"]
            for t in ("zenoh", "inproc")}
    assert meta == {"zenoh": "zenoh", "inproc": "inproc"}
    counters: dict[str, int] = {}
    for stats in read_log(tmp_path / "inproc" / first).get("stats"):
        counters.update(stats["counters"])
    assert all(counters.get(c, 0) > 0 for c in acted), counters


def _first_variant(row: str, duration: float) -> scen_mod.Scenario:
    from forcerig.rig.judging.rows import paper_rows

    scen = scen_mod.load(str(paper_rows()[row].path),
                         {"run.clock": "lockstep", "run.duration": duration, "bisect.key": ""})
    return scen_mod.variant(scen, next(iter(scen.variants))) if scen.variants else scen


def _row_ids() -> list[str]:
    from forcerig.rig.judging.rows import paper_rows

    return list(paper_rows())


@pytest.mark.slow
@pytest.mark.parametrize("row", _row_ids())
def test_every_paper_row_runs_on_the_rig_as_inproc_runs_it(tmp_path: Path, row: str,
                                                          no_leftovers: None) -> None:
    """Each row's physics is judged inproc (tests/test_section3.py, test_section45.py);
    here each row runs on the rig too -- its first variant, briefly -- and records what
    the inproc transport records, bit for bit."""
    from forcerig.rig.launch.inproc import launch

    bench = _hash_bench()
    scen = _first_variant(row, 0.3)
    prints = {}
    for transport in ("zenoh", "inproc"):
        out = tmp_path / f"{transport}.mcap"
        res = launch(scen, out, Setup(transport=transport), progress=False)
        assert res.ok, res.failure
        prints[transport] = bench.fingerprint(out)["topics"]
    assert prints["zenoh"] == prints["inproc"]
    assert prints["zenoh"]["forcerig/plant/state"]["n"] == 301


def test_a_realtime_run_inproc_is_refused_with_exit_2() -> None:
    p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1", "--clock",
                        "realtime", "--transport", "inproc", "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stdout + p.stderr
    assert "realtime run measures the transport's latency" in p.stderr
    with pytest.raises(ConfigError, match="lockstep only"):
        InprocRun(scen_mod.load("III-1", {"run.clock": "realtime"}), Path("x.mcap"))


@pytest.mark.parametrize(("flags", "named"), [
    (["--router", "tcp/127.0.0.1:7447"], "--router"),
    (["--can", "loopback"], "--can"),
    (["--port", "7400"], "--port"),
])
def test_inproc_refuses_the_rig_s_network_options_naming_the_flag(flags: list[str],
                                                                  named: str) -> None:
    p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1", "--clock",
                        "lockstep", "--transport", "inproc", "--no-progress", *flags],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stdout + p.stderr
    assert f"{named}: the inproc transport" in p.stderr
    assert "Traceback" not in p.stderr


def test_the_setup_s_transports_are_checked_and_probes_default_to_inproc() -> None:
    with pytest.raises(ConfigError, match=r"option\.transport 'udp': allowed: zenoh, inproc"):
        Setup(transport="udp")
    with pytest.raises(ConfigError, match=r"option\.probes"):
        Setup(probes="tcp")
    assert probe_setup(None).transport == "inproc"
    assert probe_setup(Setup(prefix="other")).prefix == "other"
    assert probe_setup(Setup(probes="zenoh")).transport == "zenoh"
    assert probe_setup(Setup(), clock="realtime").transport == "zenoh"  # realtime: the rig


def test_the_inproc_can_bus_hands_frames_to_the_others_and_is_not_a_user_s_spec() -> None:
    a, b, c = (open_can("inproc:t1") for _ in range(3))
    try:
        msg = can.Message(arbitration_id=0x1A0, data=b"\x01\x02", is_extended_id=False)
        a.send(msg)
        assert a.recv(0) is None  # not its own
        for bus in (b, c):
            got = bus.recv(0)
            assert got is not None and bytes(got.data) == b"\x01\x02" and got.timestamp > 0
            assert bus.recv(0) is None
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    assert "t1" not in InprocCanBus._channels
    with pytest.raises(ConfigError, match="inproc is the bus of the inproc transport"):
        resolve_can_spec("inproc:x", None)
    with pytest.raises(can.CanOperationError):
        a.send(msg)


def test_an_inproc_inbox_counts_and_drops_a_malformed_payload() -> None:
    logged: list[tuple[str, bytes]] = []
    hub = Hub(lambda k, p: logged.append((k, p)))
    rt = InprocRuntime("controller", hub)
    box = rt.inbox(schema.STATE)
    hub.put(str(schema.STATE), b'{"step": "not a state"}', True)
    assert box.wait() is None
    assert rt.counters["malformed_plant/state"] == 1
    assert logged and logged[0][0] == "forcerig/plant/state"  # the log has it as it came


def test_a_law_that_fails_stops_an_inproc_run_with_its_log_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from forcerig.controller.section3 import laws

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise ValueError("a law's own bug")

    monkeypatch.setattr(laws, "joint_pd", broken)
    scen = scen_mod.load("III-1", {"run.clock": "lockstep", "run.duration": 0.2})
    out = tmp_path / "bad.mcap"
    res = InprocRun(scen, out, progress=False).run()
    assert not res.ok
    assert res.failure.startswith("controller reported"), res.failure
    assert "a law's own bug" in res.failure
    log = read_log(out)
    assert log.metadata["failure"]["reason"] == res.failure
    assert len(log.get("plant/state")) >= 1  # what ran is in the log, and the log is whole
    assert log.scenario.run.id == "III-1"
    assert "a law's own bug" in (out.with_suffix(".logs") / "controller.log").read_text()


def test_a_node_that_cannot_be_built_fails_the_run_naming_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from forcerig.sensor import node as sensor_node

    def broken(self: Any, *args: Any, **kwargs: Any) -> None:
        raise ValueError("no sensor today")

    monkeypatch.setattr(sensor_node.SensorNode, "__init__", broken)
    out = tmp_path / "nosensor.mcap"
    res = InprocRun(scen_mod.load("III-1", {"run.clock": "lockstep", "run.duration": 0.1}),
                    out, progress=False).run()
    assert not res.ok
    assert res.failure == "sensor reported error: ValueError: no sensor today"
    log = read_log(out)  # finished, with the failure in it, and nothing stepped
    assert log.metadata["failure"]["reason"] == res.failure
    assert not log.get("plant/state")
    said = {(e.node, e.kind) for e in res.events}
    assert ("sensor", "error") in said and ("sensor", "done") not in said
    assert ("controller", "done") not in said  # never built: it never ran
