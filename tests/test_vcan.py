"""The vcan tier: the rig's CAN traffic on a real SocketCAN interface, seen with can-utils.

Runs where ``vcan0`` is up (natively, or in the microVM that ``./dev test`` boots where
the kernel has no CAN; docs/tests.md, "Tests on vcan"); skips elsewhere, saying how to enable it.
Everything here except the last test keeps dartpy out: the plant is played by the test
(:class:`FakePlant`, over Zenoh), so that the tier fits under software emulation.

- the sensor's frames captured by ``candump`` decode with the DBC to the wrench the
  plant published, within the sensor model's noise and quantisation;
- a tare sent with ``cansend`` zeroes the reading;
- malformed traffic from ``cansend``/``cangen`` (a wrong length, unknown ids, a counter
  that jumps, a flood) is counted and dropped while the controller keeps answering, and
  the log keeps everything;
- a burst of lost frames is seen in the sample counter and the controller flags the
  F/T data stale;
- a closed-loop lockstep run over vcan0 records the same values as over the loopback hub.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from forcerig.bus.can.canbus import vcan_available
from forcerig.bus.can.vcan import HOW_TO, kernel_can, up
from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import Event, JointState, PlantTruth, RunControl
from forcerig.bus.wire.session import free_port, open_session, wait_peers
from forcerig.rig import scenario
from forcerig.rig.launch.orchestrator import Orchestrator
from forcerig.rig.launch.setup import Setup
from forcerig.rig.metrics.analysis import read_log
from forcerig.sensor import protocol

pytestmark = [pytest.mark.vcan, pytest.mark.slow]

IFACE = "vcan0"
CAN_UTILS = ("candump", "cansend", "cangen")
Q0 = [0.0, 1.2, 2.8, 0.0, -0.8584073464102066, 0.0]
W = np.array([0.5, -0.3, 0.2, 3.0, -2.0, 15.0])  # the wrench the fake plant reports, [N m; N]
SENSOR = {"sensor.noise_force": 0.05, "sensor.noise_torque": 0.002, "sensor.cutoff_hz": 0.0,
          "sensor.tare_at_start": False, "run.clock": "realtime"}


@pytest.fixture(scope="module")
def vcan0() -> str:
    """vcan0, up (brought up here when root and the kernel can), or a skip saying why."""
    if not vcan_available(IFACE) and os.geteuid() == 0 and not kernel_can().why_not:
        try:
            up([IFACE])
        except Exception as exc:  # reported in the skip below
            print(f"vcan up failed: {exc}")
    if not vcan_available(IFACE):
        why = kernel_can().why_not or f"{IFACE} is not up (forcerig vcan up, as root)"
        pytest.skip(f"no {IFACE}: {why}; {HOW_TO}")
    missing = [t for t in CAN_UTILS if shutil.which(t) is None]
    if missing:
        pytest.skip(f"can-utils missing ({', '.join(missing)}): apt-get install can-utils")
    return IFACE


def _cansend(frame: str) -> None:
    subprocess.run(["cansend", IFACE, frame], check=True, timeout=30)


def _frame_text(msg: can.Message) -> str:
    """A python-can message as cansend's ID#DATA."""
    return f"{msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}"


class FakePlant:
    """Plays the plant (and optionally the sensor) over Zenoh, without DART.

    Publishes a constant joint state and the truth ``wrench`` each step, ``dt_wall``
    apart, calling ``hook(k)`` first (to inject CAN traffic at known steps); declares
    the liveliness tokens of the nodes it plays, waits for the orchestrator's start, and
    says ``done`` at the end, as a real node would.
    """

    def __init__(self, endpoint: str, n: int, hook: Callable[[int], None] | None = None,
                 nodes: tuple[str, ...] = ("plant",), dt_wall: float = 0.002) -> None:
        self.endpoint, self.n, self.hook, self.nodes, self.dt_wall = (endpoint, n, hook, nodes,
                                                                      dt_wall)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self._body()
        except BaseException as exc:  # reported by the test
            self.error = exc

    def _body(self) -> None:
        deadline = time.monotonic() + 300  # the router starts slowly under emulation
        while True:
            try:
                s = open_session(self.endpoint)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        # as a real node does before it says it is ready: direct links to the orchestrator
        # and the real nodes first (messages sent while a link is still forming can be
        # lost, and under emulation that takes seconds)
        wait_peers(s, 4 - len(self.nodes), 120)
        started = threading.Event()
        s.declare_subscriber(schema.key("control"), lambda m: started.set() if RunControl.from_json(
            m.payload.to_bytes()).cmd == "start" else None)
        tokens = [s.liveliness().declare_token(schema.key(f"{schema.ALIVE}/{n}"))
                  for n in self.nodes]
        pub_state = s.declare_publisher(schema.key("plant/state"), express=True)
        pub_truth = s.declare_publisher(schema.key("plant/truth"), express=True)
        if not started.wait(300):
            raise TimeoutError("no start from the orchestrator")
        for k in range(self.n + 1):
            if self.hook is not None:
                self.hook(k)
            now = time.monotonic_ns()
            pub_state.put(JointState(step=k, t=k * 1e-3, seq=k, send_ns=now, q=Q0, dq=[0.0] * 6,
                                     tau=[0.0] * 6, cmd_step=-1, cmd_seq=-1, cmd_recv_ns=0,
                                     mode="run").to_json())
            pub_truth.put(PlantTruth(step=k, t=k * 1e-3, seq=k, send_ns=now,
                                     wrench_S=W.tolist(), tip_W=[0.47, -0.15, 0.65],
                                     f_contact_W=[0.0, 0.0, 15.0], f_dist_W=[0.0] * 3,
                                     p_dist_W=[0.47, -0.15, 0.65], in_contact=True,
                                     env_x=0.0).to_json())
            time.sleep(self.dt_wall)
        time.sleep(0.5)  # let the last samples through
        for node in self.nodes:  # as a node does: done first, then close
            s.put(schema.key(f"event/{node}"), Event(node=node, kind="done", step=self.n,
                                                     send_ns=time.monotonic_ns(),
                                                     severity="info", detail="").to_json())
        for t in tokens:
            t.undeclare()
        s.close()


def _orchestrate(scen: scenario.Scenario, out: Path, external: tuple[str, ...],
                 hook: Callable[[int], None] | None, steps: int | None = None) -> Any:
    port = free_port()
    orch = Orchestrator(scen, out, Setup(can=f"socketcan:{IFACE}", external=external,
                                         port=port), progress=False)
    result: dict[str, Any] = {}
    t = threading.Thread(target=lambda: result.setdefault("r", orch.run()))
    t.start()
    deadline = time.monotonic() + 300
    while orch.hub is None and t.is_alive() and time.monotonic() < deadline:
        time.sleep(0.2)  # the bus process (router) is up once the hub is
    plant = FakePlant(f"tcp/127.0.0.1:{port}", steps or scen.n_steps, hook, external)
    t.join(900)
    plant.thread.join(60)
    assert plant.error is None, plant.error
    return result["r"]


# -- run A: the real sensor and controller on vcan0, can-utils around them --------------
N_A = 1000
TARE_AT, WRONG_LEN_AT, UNKNOWN_AT, JUMP_AT, FLOOD_AT = 400, 600, 650, 700, 800
FLOOD_FRAMES = 2000


@pytest.fixture(scope="module")
def run_a(vcan0: str, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One realtime run with candump recording, a tare and every kind of bad traffic."""
    tmp = tmp_path_factory.mktemp("vcan_a")
    # the test's plant plays N_A steps and ends the run by leaving; the scenario is longer
    # only for the orchestrator's budget of a realtime run (5 x its duration + 60 s): under
    # the microVM's emulation the test's plant, with its cansend/cangen hooks and the quiet
    # bus it waits for, took more than the 65 s of a 1 s run (twice in CI)
    scen = scenario.load("sweep-direct", {**SENSOR, "run.duration": 10.0})
    dump_path = tmp / "candump.log"
    dump = subprocess.Popen(["candump", "-L", vcan0], stdout=dump_path.open("w"),
                            stderr=subprocess.DEVNULL)
    jump: dict[str, Any] = {}
    newest: dict[str, Any] = {}
    # the jump is made from the sensor's newest counter as the bus carries it (the sensor may
    # lag the test's plant under emulation: a jump computed from the plant's step could read
    # "backwards"); a watcher of the bus keeps that counter
    watching = threading.Event()
    watch_bus = can.Bus(interface="socketcan", channel=vcan0)

    def watch() -> None:
        asm = protocol.FrameAssembler()
        while not watching.is_set():
            m = watch_bus.recv(0.1)
            if m is not None and m.arbitration_id in (protocol.FT_DATA_A_ID,
                                                      protocol.FT_DATA_B_ID):
                r = asm.feed(m, 0)
                if r is not None:
                    newest.update(counter=r.counter, t=time.monotonic())

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()

    def hook(k: int) -> None:
        if k == TARE_AT:
            _cansend(_frame_text(protocol.encode_command(protocol.CMD_BIAS)))
        elif k == WRONG_LEN_AT:
            _cansend(f"{protocol.FT_DATA_A_ID:03X}#0102")  # DLC 2 instead of 8
        elif k == UNKNOWN_AT:
            _cansend("123#DEADBEEF")
            subprocess.run(["cangen", vcan0, "-I", "7A0", "-L", "8", "-n", "20", "-g", "1"],
                           check=True, timeout=60)
        elif k == JUMP_AT:  # a valid pair whose counter is 100 ahead of the sensor's
            # this hook holds the test's plant before step k: once the sensor has answered
            # every truth so far the bus is quiet, and nothing can come between the two frames
            deadline = time.monotonic() + 30
            while time.monotonic() - newest.get("t", 0.0) < 0.2 < deadline - time.monotonic():
                time.sleep(0.01)
            counts, _ = protocol.wrench_to_counts(W)
            c = (newest["counter"] + 100) % 256
            pair = protocol.encode_sample(counts, 0, c)
            for f in pair:
                watch_bus.send(f)
            jump.update(counter=c, data=[bytes(f.data) for f in pair])
        elif k == FLOOD_AT:
            subprocess.run(["cangen", vcan0, "-I", f"{protocol.FT_DATA_A_ID:03X}", "-L", "8",
                            "-D", "r", "-n", str(FLOOD_FRAMES), "-g", "0", "-i"], check=True,
                           timeout=120)  # -i: a full socket buffer drops, as a real bus would

    try:
        res = _orchestrate(scen, tmp / "a.mcap", ("plant",), hook, N_A)
    finally:
        watching.set()
        watcher.join(5)
        watch_bus.shutdown()
        dump.terminate()
        dump.wait(10)
    frames = []
    for line in dump_path.read_text().splitlines():
        parts = line.split()  # (time) iface ID#DATA
        if len(parts) == 3 and "#" in parts[2]:
            ident, data = parts[2].split("#", 1)
            frames.append(can.Message(arbitration_id=int(ident, 16), is_extended_id=False,
                                      data=bytes.fromhex(data)))
    log = read_log(tmp / "a.mcap")
    stats = {m["node"]: m["counters"] for m in log.get("stats")}
    return {"res": res, "frames": frames, "log": log, "stats": stats, "jump": jump}


def _sensor_readings(frames: list[can.Message], until_id: int | None = None
                     ) -> list[protocol.FTReading]:
    """Decode the sensor's frames (ids A and B only) with the DBC, in bus order."""
    asm = protocol.FrameAssembler()
    out = []
    for m in frames:
        if until_id is not None and m.arbitration_id == until_id:
            break
        r = asm.feed(m, 0)
        if r is not None:
            out.append(r)
    return out


def test_sensor_frames_captured_by_candump_decode_to_the_true_wrench(run_a: dict) -> None:
    assert run_a["res"].ok, run_a["res"].failure
    readings = _sensor_readings(run_a["frames"], until_id=protocol.FT_CMD_ID)  # before the tare
    assert len(readings) > 300
    got = np.asarray([r.wrench_S for r in readings])
    quantum = protocol.counts_to_wrench(np.ones(6))
    sigma = np.array([0.002] * 3 + [0.05] * 3)
    assert np.all(np.abs(got - W) <= 6 * sigma + quantum), np.abs(got - W).max(axis=0)
    mean_err = np.abs(got.mean(axis=0) - W)
    assert np.all(mean_err <= 4 * sigma / np.sqrt(len(got)) + quantum / 2), mean_err
    # and they are the very frames the sensor logged sending
    sent = {m["sample"]: m["wrench_S"] for m in run_a["log"].get("sensor/sample")}
    assert all(np.allclose(r.wrench_S, sent[r.sample]) for r in readings[:200])


def test_a_tare_sent_with_cansend_zeroes_the_reading(run_a: dict) -> None:
    log = run_a["log"]
    samples = log.get("sensor/sample")
    before = np.asarray([m["wrench_S"] for m in samples if 100 <= m["step"] < TARE_AT])
    after = np.asarray([m["wrench_S"] for m in samples
                        if TARE_AT + 50 <= m["step"] < WRONG_LEN_AT])
    # the tare takes one noisy sample as the zero: its mean is 0 within that sample's noise
    tol = 4 * np.array([0.002] * 3 + [0.05] * 3) + protocol.counts_to_wrench(np.ones(6))
    assert np.all(np.abs(before.mean(axis=0) - W) < tol)
    assert np.all(np.abs(after.mean(axis=0)) < tol), after.mean(axis=0)
    assert run_a["stats"]["sensor"].get(f"command_{protocol.CMD_BIAS}") == 1


def _bad_traffic_events(log: Any) -> str:
    return " ".join(e["detail"] for e in log.get("event/controller")
                    if e["kind"] == "can_bad_traffic")


def test_a_frame_of_the_wrong_length_is_counted_and_dropped(run_a: dict) -> None:
    c = run_a["stats"]["controller"]
    assert c["can_malformed"] >= 1
    assert "malformed" in _bad_traffic_events(run_a["log"])


def test_unknown_ids_are_counted_and_dropped(run_a: dict) -> None:
    c = run_a["stats"]["controller"]
    assert c["can_unknown_id"] >= 21  # 123#... once and 20 frames of 0x7A0 from cangen
    assert "unknown_id" in _bad_traffic_events(run_a["log"])
    recorded = run_a["log"].topics[f"can/socketcan_{IFACE}"]  # the log keeps them too
    assert sum(1 for f in recorded if f["arbitration_id"] == 0x7A0) == 20


def test_a_counter_that_jumps_is_counted_and_the_stream_resynchronises(run_a: dict) -> None:
    c = run_a["stats"]["controller"]
    # the samples the injected pair skips, as the bus carried them (candump, in bus order):
    # from the sensor's last sample before the pair to the pair's counter; samples the sensor
    # sent between the test's look at the bus and its cansend shorten the jump a little
    frames, jump = run_a["frames"], run_a["jump"]
    assert "data" in jump, "the jump was never sent"
    at = next(i for i in range(len(frames)) if bytes(frames[i].data) == jump["data"][0])
    assert bytes(frames[at + 1].data) == jump["data"][1], "a frame came between the pair"
    before = _sensor_readings(frames[:at])[-1].counter
    skipped = (jump["counter"] - before - 1) % 256
    assert skipped == 99  # sent on a quiet bus: 100 ahead of the sensor's last sample
    assert c["can_lost"] >= skipped
    assert c["can_counter_jump"] >= 1  # and the sensor's next one, "backwards"
    # the controller still gets fresh readings after it: not stale at the end
    cmds = run_a["log"].get("controller/command")
    tail = [m for m in cmds if JUMP_AT + 50 <= m["step"] < FLOOD_AT]
    assert tail and sum(m["ft_stale"] for m in tail) <= len(tail) // 10


def test_a_flood_is_counted_and_the_controller_keeps_running(run_a: dict) -> None:
    res, log = run_a["res"], run_a["log"]
    assert res.ok, res.failure  # nothing crashed, the run ended normally
    c = run_a["stats"]["controller"]
    flood = sum(1 for f in run_a["log"].topics[f"can/socketcan_{IFACE}"]
                if f["arbitration_id"] == protocol.FT_DATA_A_ID) - (N_A + 1) - 1
    # cangen -i drops what a full socket buffer refuses (under emulation most of it):
    # the flood is what the bus carried, as the recorder saw it
    assert flood >= 100
    assert c["can_frames"] >= 2 * N_A + flood // 2
    assert c["can_unpaired"] >= flood // 4  # A after A after A ...
    cmds = log.get("controller/command")
    assert any(m["step"] > FLOOD_AT + 100 for m in cmds)  # still answering after it
    assert {"controller", "sensor"} <= set(run_a["stats"])  # both said goodbye, log complete


# -- run B: the test plays plant and sensor, and loses a burst of frames ------------------
N_B, BURST = 600, range(300, 340)


def test_a_burst_of_lost_frames_is_seen_in_the_counter_and_the_data_is_stale(
        vcan0: str, tmp_path: Path) -> None:
    bus = can.Bus(interface="socketcan", channel=vcan0)
    counts, _ = protocol.wrench_to_counts(W)

    def hook(k: int) -> None:
        if k not in BURST:
            for m in protocol.encode_sample(counts, 0, k % 256):
                bus.send(m)

    scen = scenario.load("sweep-direct", {**SENSOR, "run.duration": N_B * 1e-3})
    try:
        res = _orchestrate(scen, tmp_path / "b.mcap", ("plant", "sensor"), hook)
    finally:
        bus.shutdown()
    assert res.ok, res.failure
    log = read_log(tmp_path / "b.mcap")
    c = {m["node"]: m["counters"] for m in log.get("stats")}["controller"]
    assert c["can_lost"] == len(BURST)
    cmds = log.get("controller/command")
    assert not [m for m in cmds if m["ft_sample"] in BURST]  # no reading from the burst
    # a state of the burst answered with the reading from before it: more than
    # stale_samples (5) old, flagged stale. (One answered late, under the microVM's
    # emulation, may have the first reading after the burst in hand: that one is fresh,
    # and it says so; CI saw one in a run.)
    inside = [m for m in cmds if BURST.start + 10 <= m["step"] < BURST.stop]
    old = [m["ft_stale"] for m in inside if m["ft_sample"] < BURST.start]
    assert len(old) >= len(inside) // 2 > 0 and all(old)
    assert all(not m["ft_stale"] for m in inside if m["ft_sample"] >= BURST.stop)
    before = [m["ft_stale"] for m in cmds if 50 <= m["step"] < BURST.start]
    assert before and sum(before) <= len(before) // 10
    assert any(e["kind"] == "can_bad_traffic" and "lost" in e["detail"]
               for e in log.get("event/controller"))


# -- run C: the closed loop, with DART, over vcan0 and over the loopback hub ---------------
def test_a_closed_loop_lockstep_run_over_vcan0_records_what_the_loopback_run_does(
        vcan0: str, tmp_path: Path) -> None:
    scen = scenario.load("sweep-direct", {"run.duration": 0.1})
    values = {}
    for can_spec in (f"socketcan:{vcan0}", "loopback"):
        out = tmp_path / f"{can_spec.split(':')[0]}.mcap"
        res = Orchestrator(scen, out, Setup(can=can_spec), progress=False).run()
        assert res.ok, res.failure
        log = read_log(out)
        assert log.metadata["forcerig"]["can"].startswith(can_spec)
        values[can_spec] = ([m["q"] for m in log.get("plant/state")],
                            [m["tau"] for m in log.get("controller/command")],
                            [m["counts"] for m in log.get("sensor/sample")])
    assert values[f"socketcan:{vcan0}"] == values["loopback"]
