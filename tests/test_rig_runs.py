"""The rig as its users meet it: determinism, logs, failures, Ctrl-C, nodes run alone."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from forcerig.bus.wire.schema import Command, JointState
from forcerig.bus.wire.session import free_port, open_session
from forcerig.errors import RigError
from forcerig.rig import scenario
from forcerig.rig.judging.verdict import analyse, analyse_log, format_analysis
from forcerig.rig.launch.orchestrator import Orchestrator
from forcerig.rig.launch.setup import Setup
from forcerig.rig.metrics import analysis
from forcerig.rig.metrics.analysis import ANALYSED, WAITED, read_log

pytestmark = pytest.mark.slow

SHORT = {"run.duration": 0.4, "disturbance.kind": "constant"}


def short(**extra: object) -> scenario.Scenario:
    return scenario.load("III-1", {**SHORT, **extra})


def test_lockstep_same_seed_same_values_other_seed_other_noise(
        tmp_path: Path, no_leftovers: None) -> None:
    runs = {}
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        res = Orchestrator(short(**{"run.seed": seed}), tmp_path / f"{name}.mcap",
                           progress=False).run()
        assert res.ok, res.failure
        log = read_log(tmp_path / f"{name}.mcap")
        runs[name] = (
            [m["q"] for m in log.get("plant/state")],
            [m["tau"] for m in log.get("controller/command")],
            [m["counts"] for m in log.get("sensor/sample")],
            [f["data"] for f in log.topics["can/loopback"]],
        )
    assert runs["a"] == runs["b"]  # bit for bit, every recorded value
    assert runs["a"][0] == runs["c"][0]  # the noise does not reach the Section III laws
    assert runs["a"][2] != runs["c"][2]  # but the sensor noise follows the seed


@pytest.mark.parametrize("row", ["III-1", "V-1"])
def test_the_analysis_of_the_fields_it_reads_is_that_of_the_whole_log(
        row: str, tmp_path: Path, no_leftovers: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """``read_log(path, ANALYSED)`` (``forcerig analyse``, ``run``) keeps only the fields
    the analysis reads: what it says is the same to the last digit as from the whole
    log, free space and contact, CAN check included (and that check the same whatever
    the slices it takes the frames in)."""
    out = tmp_path / "a.mcap"
    res = Orchestrator(scenario.load(row, {"run.duration": 0.6}), out, progress=False).run()
    assert res.ok, res.failure
    whole, part = read_log(out), read_log(out, ANALYSED)
    assert {t: len(v) for t, v in part.topics.items()} == {
        t: len(v) for t, v in whole.topics.items()}
    assert len(part.get("plant/state")[0]) < len(whole.get("plant/state")[0])  # cut
    a, b = analyse_log(whole).to_dict(), analyse_log(part).to_dict()
    assert a == b
    assert b["can_check"]["samples_decoded"] > 0 and b["latency"]
    # the CAN check was folded as the log was read (none of its frames kept), and says
    # what the check of the whole log says, whatever slices that one takes the frames in
    assert whole.can is None and part.can is not None and part.can.exact
    assert not part.get("plant/truth").cols.keys() & {"wrench_S"}
    whole_check = analysis.can_check(whole)
    assert analysis.can_check(part) == whole_check
    monkeypatch.setattr(analysis, "CHECK_SLICE", 7)
    assert analysis.can_check(whole) == whole_check
    part.can.exact = False  # joins the fold found ambiguous: the log is checked whole
    assert analysis.can_check(part) == whole_check


def test_log_has_every_message_with_registered_schemas(out: Path, no_leftovers: None) -> None:
    s = short()
    res = Orchestrator(s, out, progress=False).run()
    assert res.ok, res.failure
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {sid: json.loads(sc.data) for sid, sc in summary.schemas.items()
                   if sc.encoding == "jsonschema"}
        # the rig's own channels are JSON; Foxglove's view (viz/*) is foxglove-sdk's
        # protobuf where Foxglove has a schema of its own (tests/test_foxglove.py)
        assert {sc.encoding for sc in summary.schemas.values()} == {"jsonschema", "protobuf"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        seen: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            if schema.encoding == "protobuf":
                assert channel.topic.startswith("forcerig/viz/")
                seen[channel.topic] = seen.get(channel.topic, 0) + 1
                continue
            assert channel.message_encoding == "json"
            obj = json.loads(message.data)
            if seen.get(channel.topic, 0) < 20:  # validate a sample of every channel
                jsonschema.validate(obj, schemas[schema.id])
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    n = s.n_steps
    assert seen["forcerig/plant/state"] == n + 1
    assert seen["forcerig/plant/truth"] == n + 1
    assert seen["forcerig/sensor/sample"] == n + 1
    assert seen["forcerig/controller/command"] == n + 1
    assert seen["can/loopback"] == 2 * (n + 1)  # two frames a sample
    assert json.loads(meta["forcerig"]["scenario"])["run"]["seed"] == s.run.seed
    assert meta["forcerig"]["can"].startswith("loopback:127.0.0.1:")
    a = analyse(out)
    assert all(v.lost == 0 for v in a.lost.values())
    assert a.can_check.samples_decoded == n + 1
    assert a.can_check.decoded_differs_from_sent == 0
    assert a.latency["plant->controller (state)"].n == n + 1
    assert a.loop_delay.histogram == {"1": n - 1}  # lockstep, command_delay = 1


def in_background(orch: Orchestrator) -> tuple[threading.Thread, dict]:
    """Run the orchestrator in a thread; its RunResult lands in result["r"]."""
    result: dict = {}
    t = threading.Thread(target=lambda: result.setdefault("r", orch.run()))
    t.start()
    return t, result


def command_for(st: JointState, tau: list[float], seq: int) -> bytes:
    """A Command answering state ``st`` (what a controller would send)."""
    return Command(step=st.step, seq=seq, send_ns=time.monotonic_ns(), tau=tau,
                   state_seq=st.seq, state_recv_ns=0, ft_sample=-1, ft_recv_ns=0,
                   ft_stale=True, err=[0.0] * 6, status="ok", tick=st.step).to_json()


@contextmanager
def fake_controller(port: int, answer):
    """A controller of the test's own: ``answer(publisher, state)`` for every state."""
    sess = open_session(f"tcp/127.0.0.1:{port}")
    pub = sess.declare_publisher("forcerig/controller/command")
    sub = sess.declare_subscriber(
        "forcerig/plant/state",
        lambda smp: answer(pub, JointState.from_json(smp.payload.to_bytes())))
    token = sess.liveliness().declare_token("forcerig/alive/controller")
    try:
        yield
    finally:
        token.undeclare()
        sub.undeclare()
        sess.close()


def _wait_for(pred, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _states_on_disk(path: Path) -> int:
    """The states a log being written holds so far (0 before its first bytes are there)."""
    try:
        return len(read_log(path).get("plant/state"))
    except RigError:
        return 0


def test_a_child_that_dies_stops_the_run_and_the_log_survives(
        out: Path, no_leftovers: None) -> None:
    orch = Orchestrator(short(**{"run.duration": 60.0}), out, progress=False)
    t, result = in_background(orch)
    _wait_for(lambda: "controller" in orch.children and orch.alive >= {"plant", "controller"},
              120)
    # the log on disk (the recorder puts its chunks there as it goes) holds > 100 states:
    # how long that takes is the machine's (0.5 s of sleep was 72 steps on a slow CI run)
    _wait_for(lambda: _states_on_disk(out) > 100, 120)
    killed = time.monotonic()
    orch.children["controller"].send_signal(signal.SIGKILL)
    t.join(30)
    assert not t.is_alive()
    res = result["r"]
    assert not res.ok
    assert "controller" in res.failure and "killed by SIGKILL" in res.failure
    assert time.monotonic() - killed < 1.0 + 3.0 + 2.0  # detect < 1 s, grace, file close
    log = read_log(out)  # readable, with what happened before the crash
    assert len(log.get("plant/state")) > 100
    assert "failure" in log.metadata


def test_ctrl_c_stops_everything_and_keeps_the_log(out: Path, no_leftovers: None,
                                                   forcerig_run) -> None:
    rig = forcerig_run(["III-1", "--set", "run.duration=60", "--out", str(out),
                        "--no-progress"])
    rig.wait_ready()
    _wait_for(lambda: _states_on_disk(out) > 10, 120)  # running: the machine says how soon
    p = rig.p
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=30)
    assert p.returncode != 0
    assert "interrupted" in stdout + stderr
    assert len(read_log(out).get("plant/state")) > 10


def test_plant_refuses_nan_and_absurd_torques_and_counts_bad_payloads(
        out: Path, no_leftovers: None) -> None:
    """A controller of our own answers with absurd torques, each followed by a NaN torque
    (which the wire writes as null: not a number, so malformed) and garbage: the plant
    refuses the first, counts and drops the others, and holds the arm."""
    port = free_port()
    s = short(**{"run.duration": 0.3, "disturbance.kind": "none"})  # nothing pushes the arm
    orch = Orchestrator(s, out, Setup(can="virtual:nan-test", external=("controller",),
                                      port=port), progress=False)
    t, result = in_background(orch)
    _wait_for(lambda: orch.hub is not None, 60)
    time.sleep(0.5)
    sent = {"n": 0}

    def answer(pub: zenoh.Publisher, st: JointState) -> None:
        pub.put(command_for(st, [1e6] * 6, sent["n"]))
        nan = command_for(st, [float("nan")] * 6, sent["n"])
        assert b"null" in nan  # JSON has no NaN: the encoder writes null
        pub.put(nan)
        pub.put(b"\xff not json")
        sent["n"] += 1

    with fake_controller(port, answer):
        t.join(120)
    res = result["r"]
    assert res.ok, res.failure
    log = read_log(out)
    plant = next(m for m in log.get("stats") if m["node"] == "plant")["counters"]
    n = s.n_steps
    assert plant["torque_refused"] == n - 1  # every command from step 0 on, applied at 1..n-1
    # what follows each command reaches the plant before the next command it waits for;
    # the plant waits for the commands of states 0..n-2, so the two bad payloads after
    # states 0..n-3 are counted for sure (the last ones may come after it closed)
    assert plant["malformed_controller/command"] >= 2 * (n - 2)
    q = np.asarray([m["q"] for m in log.get("plant/state")])
    assert np.all(np.isfinite(q))
    assert np.max(np.abs(q - q[0])) < 1e-3  # held: gravity compensation plus damping
    assert all(m["mode"] == "hold" for m in log.get("plant/state"))
    kinds = {m["kind"] for m in log.topics.get("forcerig/event/plant", [])}
    assert "torque_refused" in kinds


def test_a_node_started_alone_joins_the_rig(tmp_path: Path, no_leftovers: None,
                                            forcerig_run) -> None:
    out = tmp_path / "ext.mcap"
    rig = forcerig_run(["III-1", "--set", "run.duration=2", "--external", "sensor", "--out",
                        str(out), "--no-progress"])
    rig.wait_ready(["--scenario", "III-1", "--set", "run.duration=2"])
    assert rig.node is not None, "the orchestrator did not say how to start the node"
    stdout, stderr = rig.p.communicate(timeout=120)
    assert rig.p.returncode == 0, stdout + stderr
    assert rig.node.wait(timeout=30) == 0
    assert "REPRODUCED" in stdout
    assert len(read_log(out).get("sensor/sample")) == 2001


def _realtime_demo(out: Path) -> tuple[scenario.Scenario, dict, list[dict], int]:
    s = scenario.load("scenarios/demo.toml", {"run.clock": "realtime", "run.duration": 1.5})
    res = Orchestrator(s, out, progress=False).run()
    assert res.ok, res.failure
    a = analyse(out)
    log = read_log(out)
    steps = int(a.stats["plant"].values["steps"])
    if steps < s.n_steps:  # stopped early: only by a limit, and it says so
        kinds = {e["kind"] for e in log.topics.get("forcerig/event/plant", [])}
        assert "limit_stop" in kinds
    return s, a, log.get("plant/state"), steps


def test_realtime_run_paces_the_plant_and_reports_lateness(
        out: Path, no_leftovers: None) -> None:
    """Pacing and lateness reporting, whatever the loop's stability on this machine: on a
    saturated machine the realtime loop delay can destabilise the arm, and the plant
    then stops the run at its limit (reported); the steps it ran must still be paced."""
    s, a, states, steps = _realtime_demo(out)
    assert states[0]["step"] == 0 and states[-1]["step"] == steps
    span_s = (states[-1]["send_ns"] - states[0]["send_ns"]) / 1e9
    assert span_s >= 0.99 * steps * s.run.dt  # k steps took >= k dt of wall time
    assert a.stats["plant"].counters["commands_seen"] > 0
    assert a.latency["end to end (state sent -> its command at the plant)"].n > 0
    assert os.path.getsize(out) > 0


def test_realtime_log_holds_every_state_and_agrees_with_the_plant(
        out: Path, no_leftovers: None) -> None:
    _s, a, states, steps = _realtime_demo(out)
    assert len(states) == steps + 1  # every state the plant sent is in the log
    # what each process was granted is in the log, as each node's Stats say it
    got = read_log(out).metadata["scheduling"]
    assert {"plant", "sensor", "controller", "recorder", "bus"} <= set(got), got
    for node in ("plant", "sensor", "controller"):
        values = a.stats[node].values
        if values["sched_fifo"] > 0:
            assert got[node] == f"SCHED_FIFO {values['sched_fifo']:.0f}"
        else:
            assert got[node].startswith("fair"), got[node]
            assert (f"slice {values['sched_slice_us']:.0f} us" in got[node]) == (
                values["sched_slice_us"] > 0)
    # each hop in flight (sent -> arrived in the receiver) and waiting (-> used by its loop)
    assert all(a.latency[h].n > 0 and a.waiting[h].n > 0 for h in WAITED), a.waiting
    cmds, samples = read_log(out).get("controller/command"), read_log(out).get("sensor/sample")
    assert all(c["state_used_ns"] >= c["state_recv_ns"] > 0 for c in cmds)
    assert all(m["truth_used_ns"] >= m["truth_recv_ns"] > 0 for m in samples)
    ld = a.loop_delay  # the log's loop delays and the plant's own count agree
    plant = a.stats["plant"].counters
    assert ld.n == plant["commands_seen"] > 0
    assert ld.late == plant["late_commands"]


def test_sensor_obeys_a_tare_sent_on_the_can_bus(out: Path, no_leftovers: None) -> None:
    """Before the tare the sensor reads the tool's weight; after it, about zero."""
    import can

    from forcerig.sensor import protocol

    s = short(**{"run.duration": 1.0, "disturbance.kind": "none", "sensor.noise_force": 0.0,
                 "sensor.noise_torque": 0.0})
    orch = Orchestrator(s, out, progress=False)
    t, result = in_background(orch)
    _wait_for(lambda: orch.alive >= {"plant", "sensor", "controller"} and orch.hub_clients >= 3,
              120)
    time.sleep(0.3)  # the run is going: tare in the middle of it
    bus_addr = orch.can_spec.split(":", 1)[1]
    bus = can.Bus(interface="forcerig_loopback", channel=bus_addr)
    bus.send(protocol.encode_command(protocol.CMD_BIAS))
    bus.shutdown()
    t.join(120)
    assert result["r"].ok, result["r"].failure
    log = read_log(out)
    samples = log.get("sensor/sample")
    tared = [m for m in samples if m["status"] & protocol.STATUS_TARED]
    before = [m for m in samples if not m["status"] & protocol.STATUS_TARED and m["step"] > 10]
    assert tared and before, "the tare did not happen during the run"
    weight = s.plant.tool_mass * 9.81
    assert np.linalg.norm(before[-1]["wrench_S"][3:]) == pytest.approx(weight, rel=0.01)
    assert np.max(np.abs(tared[-1]["wrench_S"][3:])) < 0.05  # quantisation: 1/64 N
    kinds = [m["detail"] for m in log.topics["forcerig/event/sensor"]]
    assert any("0x01" in d for d in kinds)


def test_watchdog_holds_the_arm_when_commands_stop(out: Path, no_leftovers: None) -> None:
    """Realtime: a controller that falls silent after 0.3 s; the plant holds and says so."""
    port = free_port()
    # the receipt watchdog is under test: a fake controller that lags on a loaded machine
    # must not trip the (separate, tested below) stale-command check first
    s = short(**{"run.duration": 1.5, "run.clock": "realtime", "disturbance.kind": "none",
                 "plant.stale_command": 10.0})
    orch = Orchestrator(s, out, Setup(can="virtual:watchdog-test", external=("controller",),
                                      port=port), progress=False)
    t, result = in_background(orch)
    _wait_for(lambda: orch.hub is not None, 60)
    time.sleep(0.5)
    from forcerig.controller.arm_model import ArmModel

    model = ArmModel()
    damping = np.asarray(s.plant.hold_damping)

    started: list[float] = []

    def answer(pub: zenoh.Publisher, st: JointState) -> None:
        # silence after 0.3 s of answering, by this controller's own clock: its callbacks share
        # the GIL with the recorder in this process and can lag the plant by hundreds of
        # steps, so "stop after state 300" would go on sending late answers to the end
        started[:1] = started[:1] or [time.monotonic()]
        if time.monotonic() - started[0] > 0.3:
            return
        # light damping: the wrist has no motor inertia (docs/run-and-impair.md): 5 N m s/rad
        # would ring
        tau = model.gravity(np.asarray(st.q)) - damping * np.asarray(st.dq)
        pub.put(command_for(st, tau.tolist(), st.step))

    with fake_controller(port, answer):
        t.join(120)
    assert result["r"].ok, result["r"].failure
    log = read_log(out)
    states = log.get("plant/state")
    modes = [m["mode"] for m in states]
    assert "run" in modes
    assert modes[-1] == "hold"
    trips = [e for e in log.topics["forcerig/event/plant"] if e["kind"] == "watchdog_trip"]
    assert trips
    last_recv_ns = max(m["cmd_recv_ns"] for m in states if m["mode"] == "run")
    # the trip of the silence (a loaded machine may stall this test's own controller
    # earlier too: the plant then trips and clears, as it should)
    trip = next(e for e in trips if e["send_ns"] > last_recv_ns)
    silence_ms = (trip["send_ns"] - last_recv_ns) / 1e6
    assert 50.0 <= silence_ms < 150.0  # plant.watchdog = 50 ms after the last command arrived
    assert {m["mode"] for m in states if m["send_ns"] >= trip["send_ns"]} == {"hold"}
    q = np.asarray([m["q"] for m in states])
    assert np.max(np.abs(q[-1] - q[0])) < 0.01  # held, did not fall
    # a realtime run the watchdog held is no measurement of a law: analyse says so
    a = analyse(out)
    assert "the watchdog held the arm" in a.timing
    assert "TIMING NOT MET: (c) the watchdog held the arm" in format_analysis(a)


def test_plant_does_not_apply_commands_computed_from_old_states(
        out: Path, no_leftovers: None) -> None:
    """Realtime: commands keep arriving, but each answers a state 150 steps old: stale."""
    port = free_port()
    s = short(**{"run.duration": 0.6, "run.clock": "realtime", "disturbance.kind": "none"})
    orch = Orchestrator(s, out, Setup(can="virtual:stale-test", external=("controller",),
                                      port=port), progress=False)
    t, result = in_background(orch)
    _wait_for(lambda: orch.hub is not None, 60)
    time.sleep(0.5)
    from msgspec.structs import replace

    from forcerig.controller.arm_model import ArmModel

    model = ArmModel()

    def answer(pub: zenoh.Publisher, st: JointState) -> None:
        old = replace(st, step=max(st.step - 150, 0))  # as if computed 150 ms ago
        pub.put(command_for(old, model.gravity(np.asarray(st.q)).tolist(), st.step))

    with fake_controller(port, answer):
        t.join(120)
    assert result["r"].ok, result["r"].failure
    log = read_log(out)
    plant = next(m for m in log.get("stats") if m["node"] == "plant")["counters"]
    kinds = [e["kind"] for e in log.topics["forcerig/event/plant"]]
    assert "stale_command" in kinds
    states = log.get("plant/state")
    assert all(m["mode"] == "hold" for m in states[150:])  # none applied once they are stale
    # the plant held for stale commands at many steps; at how many (rather than for the
    # watchdog, when the fake controller falls silent) is the test process's speed -- it
    # shares the GIL with the recorder: 258 of ~500 in one CI run
    assert plant["commands_stale"] > 50
