"""The field's own CAN tools on the loopback hub, and the bus load from bus time.

The recipe of docs/can.md, run as a user would: python-can's logger records the hub
(``python -m can.logger -i forcerig_loopback -c 127.0.0.1:PORT -f out.log``), is stopped
with SIGINT by its PID, and ``cantools decode sensor/ft_sensor.dbc < out.log`` decodes the
candump-format file it wrote to the values the sensor encoded.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

import can
import numpy as np
import pytest

from forcerig.bus.can.canloop import CanHub, LoopbackBus
from forcerig.rig import scenario as scen_mod
from forcerig.rig.metrics.analysis import Log, bus_load, can_check
from forcerig.sensor import protocol

DBC = Path(str(resources.files("forcerig.sensor").joinpath(protocol.DBC_RESOURCE)))


# ----------------------------------------------------------------------------- helpers


def _unread_bytes(pid: int, port: int) -> int | None:
    """Bytes the kernel holds unread for ``pid``'s TCP connection to 127.0.0.1:``port``
    (its socket's rx_queue in /proc/net/tcp), None if it has no such connection."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    with open(f"/proc/{pid}/net/tcp") as f:
        next(f)
        for line in f:
            cols = line.split()
            if cols[9] in inodes and int(cols[2].split(":")[1], 16) == port:
                return int(cols[4].split(":")[1], 16)
    return None


def _state(pid: int) -> str:
    return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]


def wait_caught_up(proc: subprocess.Popen[str], hub: CanHub, n_frames: int,
                   timeout: float = 20.0) -> None:
    """Until the logger has read and handled every frame the hub relayed to it.

    The hub counts a frame once it has handed it to every receiver's socket; then the
    logger holds it in its kernel buffer (rx_queue) until it reads it, and handles what
    it read before it sleeps again in its select. So: the hub has counted them all, the
    logger's rx_queue is empty, and after that the (one-threaded) logger is asleep.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "can.logger died"
        if hub.stats["frames"] >= n_frames and _unread_bytes(proc.pid, hub.port) == 0:
            time.sleep(0.001)  # let it run the read's frames; then it must be seen asleep
            if _state(proc.pid) == "S":
                return
        time.sleep(0.01)
    raise AssertionError(f"can.logger did not catch up in {timeout} s")


def start_logger(hub: CanHub, out: Path, *extra: str) -> subprocess.Popen[str]:
    """``python -m can.logger`` on the hub, in a process group of its own; returns once it
    is connected (its first line printed and the hub has it)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "forcerig_loopback", "-c", hub.address,
         "-f", str(out), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    first = proc.stdout.readline() if proc.stdout else ""
    assert first.startswith("Connected to LoopbackBus"), (first, proc.stderr and proc.stderr.read())
    assert hub.wait_for_clients(1, timeout=20)
    return proc


def stop_logger(proc: subprocess.Popen[str]) -> None:
    """SIGINT to the logger by its PID (it closes its file on KeyboardInterrupt)."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGINT)
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
        raise


# ----------------------------------------------------------------------------- the recipe


WRENCHES = [  # exact in counts: 1000 per N m, 64 per N
    [0.5, -0.25, 1.0, 10.0, -5.5, 42.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [-32.768, 32.767, 0.001, -512.0, 511.984375, -0.015625],
    [1.25, 2.5, -3.75, 100.5, -200.25, 300.125],
]
_LINE = re.compile(r"^\((?P<ts>[\d.]+)\) (?P<ch>\S+) (?P<id>[0-9A-F]+)#(?P<data>[0-9A-F]*) R"
                   r"(?: :: (?P<name>\w+)\((?P<sigs>.*)\))?$")


def test_can_logger_records_the_hub_and_cantools_decodes_it(tmp_path, no_leftovers):
    out = tmp_path / "out.log"
    with CanHub() as hub:
        proc = start_logger(hub, out)
        try:
            sensor = LoopbackBus(hub.address)
            try:
                assert hub.wait_for_clients(2)
                t0 = time.time()
                for counter, w in enumerate(WRENCHES, start=250):  # the counter wraps
                    counts, saturated = protocol.wrench_to_counts(w)
                    assert not saturated
                    sensor.send_many(list(protocol.encode_sample(counts, protocol.STATUS_TARED,
                                                                 counter)))
                sensor.send(protocol.encode_command(protocol.CMD_BIAS))
                t1 = time.time()
            finally:
                sensor.shutdown()
            n = 2 * len(WRENCHES) + 1
            wait_caught_up(proc, hub, n)
        finally:
            stop_logger(proc)
        assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
        channel = hub.address

    lines = out.read_text().splitlines()
    assert len(lines) == n, lines
    for line in lines:
        m = _LINE.match(line)
        assert m is not None, line
        assert m["ch"] == channel
        # the sender's time, not the logger's (candump's 6 decimals)
        assert t0 - 1e-6 <= float(m["ts"]) <= t1 + 1e-6, (line, t0, t1)

    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(DBC)], stdin=out.open(), capture_output=True, text=True,
                             timeout=60, check=True).stdout.splitlines()
    assert len(decoded) == n, decoded
    rows = []
    for line in decoded:
        m = _LINE.match(line)
        assert m is not None and m["name"], f"not decoded: {line}"
        sigs = dict(kv.split(": ", 1) for kv in m["sigs"].split(", "))
        rows.append((m["name"], {k: v.split()[0] for k, v in sigs.items()}))
    names = [r[0] for r in rows]
    assert names == ["FT_DATA_A", "FT_DATA_B"] * len(WRENCHES) + ["FT_CMD"]
    for i, w in enumerate(WRENCHES):
        a, b = rows[2 * i][1], rows[2 * i + 1][1]
        got = [float({**a, **b}[name]) for name in protocol.WRENCH_SIGNALS]
        np.testing.assert_allclose(got, w, rtol=0, atol=1e-9)
        assert int(b["FT_Counter"]) == (250 + i) % 256
        assert int(b["FT_Status"]) == protocol.STATUS_TARED
    assert rows[-1][1] == {"FT_CMD_Code": "BIAS"}


def test_can_logger_with_fd_records_fd_frames(tmp_path, no_leftovers):
    """``--fd`` (python-can's flag, as for SocketCAN): a 64-byte frame with BRS is logged as
    candump's ``ID##<flags><data>`` and read back by python-can whole."""
    out = tmp_path / "fd.log"
    fd_msg = can.Message(arbitration_id=0x123456, is_extended_id=True, is_fd=True,
                         bitrate_switch=True, data=bytes(range(64)))
    classic = can.Message(arbitration_id=0x1B0, is_extended_id=False, data=b"\x01" + bytes(7))
    with CanHub() as hub:
        proc = start_logger(hub, out, "--fd")
        try:
            tx = LoopbackBus(hub.address, fd=True)
            try:
                assert hub.wait_for_clients(2)
                tx.send(fd_msg)
                tx.send(classic)
            finally:
                tx.shutdown()
            wait_caught_up(proc, hub, 2)
        finally:
            stop_logger(proc)
        assert proc.returncode == 0
    text = out.read_text()
    assert "123456##1" + bytes(range(64)).hex().upper() in text
    got = list(can.LogReader(out))
    assert len(got) == 2
    assert got[0].is_fd and got[0].bitrate_switch and bytes(got[0].data) == bytes(range(64))
    assert got[0].arbitration_id == 0x123456 and got[0].is_extended_id
    assert not got[1].is_fd and bytes(got[1].data) == bytes(classic.data)


# ----------------------------------------------------------------------------- bus load


def _sensor_frames(n_samples: int, rate_hz: float, send_t0_ns: int = 10**12,
                   recv_squeeze: float = 1.0) -> list[dict]:
    """``n_samples`` A+B pairs sent at ``rate_hz``; the recorder saw them over
    ``recv_squeeze`` times their span (a lagging recorder that caught up: < 1)."""
    frames = []
    for i in range(n_samples):
        send = send_t0_ns + round(i * 1e9 / rate_hz)
        for aid in (protocol.FT_DATA_A_ID, protocol.FT_DATA_B_ID):
            frames.append({"arbitration_id": aid, "is_extended_id": False, "dlc": 8,
                           "data": [0] * 8, "send_ns": send, "recv_ns": 5 * 10**12 + round(
                               (send - send_t0_ns) * recv_squeeze)})
    return frames


def test_bus_load_is_taken_over_the_senders_time():
    # 1000 samples at 1 kHz = 2000 frames of 8 bytes in 1 s at 1 Mbit/s: 22.2 .. 27.0 %,
    # though the recorder read them within 0.7 s (it lagged, then caught up)
    frames = _sensor_frames(1000, 1000.0, recv_squeeze=0.7)
    bl = bus_load(frames, 1e6)
    assert bl.time_base == "send_ns"
    assert bl.load_min == pytest.approx(0.222, rel=2e-3)
    assert bl.load_max == pytest.approx(0.270, rel=2e-3)
    # the same frames without their senders' stamps: the recorder's span reads high
    for f in frames:
        f["send_ns"] = 0
    by_recv = bus_load(frames, 1e6)
    assert by_recv.time_base == "recv_ns"
    assert by_recv.load_min == pytest.approx(0.222 / 0.7, rel=2e-3)
    # ... unless the sensor's rate is known: n samples take n / rate of bus time
    by_rate = bus_load(frames, 1e6, sample_rate_hz=1000.0)
    assert by_rate.time_base == "sample_rate" and by_rate.span_s == pytest.approx(1.0)
    assert by_rate.load_min == pytest.approx(0.222) and by_rate.load_max == pytest.approx(
        0.270)


def test_bus_load_in_lockstep_is_taken_over_the_simulations_time():
    # lockstep: the sensor sent 1000 samples (1 s of simulated time at 1 kHz) in 4 s of
    # wall time; the bus's time is the simulation's, so the load is still 22-27 %
    frames = _sensor_frames(1000, 250.0)
    assert bus_load(frames, 1e6).load_min == pytest.approx(0.222 / 4, rel=2e-3)
    bl = bus_load(frames, 1e6, sample_rate_hz=1000.0, lockstep=True)
    assert bl.time_base == "sample_rate" and bl.span_s == pytest.approx(1.0)
    assert bl.load_min == pytest.approx(0.222) and bl.frames_per_s == pytest.approx(2000)
    # in realtime the frames' own stamps win over the configured rate
    assert bus_load(frames, 1e6, sample_rate_hz=1000.0).time_base == "send_ns"


def test_bus_load_edge_cases():
    frames = _sensor_frames(3, 1000.0)
    assert bus_load(frames[:1], 1e6) is None
    assert bus_load(frames, 0.0) is None
    same = [dict(f, send_ns=1, recv_ns=1) for f in frames]
    assert bus_load(same, 1e6) is None  # no span: no estimate rather than a division by 0
    # a frame without a stamp (0: unknown) makes the stamps unusable as a whole
    mixed = [dict(f) for f in frames]
    mixed[2]["send_ns"] = 0
    assert bus_load(mixed, 1e6).time_base == "recv_ns"
    # out of order in the file (lockstep frames are put at their step): the span is min..max
    assert bus_load(frames[::-1], 1e6).span_s == pytest.approx(bus_load(frames, 1e6).span_s)


@pytest.mark.parametrize(("clock", "squeeze"), [("realtime", 0.7), ("lockstep", 0.25)])
def test_can_check_reports_the_bus_load_from_bus_time(clock, squeeze):
    """The analysis of a log takes the scenario's bitrate, sensor rate and clock."""
    scen = scen_mod.with_overrides(scen_mod.load("III-1"), {"run.clock": clock}, "test")
    rate = scen.sensor.rate_hz
    # lockstep: wall time runs 4x slower than the simulation's; realtime: the sender's
    # stamps follow the rate, the recorder lagged and caught up
    frames = _sensor_frames(500, rate * (squeeze if clock == "lockstep" else 1.0),
                            recv_squeeze=squeeze)
    log = Log(path=Path("x.mcap"), metadata={"forcerig": {"scenario": scen.to_json()}},
              topics={"can/loopback": frames})
    bl = can_check(log).bus_load
    assert bl.time_base == ("sample_rate" if clock == "lockstep" else "send_ns")
    bits_min = 2 * 500 * 111  # 8-byte standard frames, no stuffing
    span = 500 / rate
    assert bl.load_min == pytest.approx(bits_min / scen.link.can_bitrate / span, rel=3e-3)
