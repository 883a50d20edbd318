"""A controller for the rig written from its exported wire contract alone.

It imports zenoh, python-can and cantools and the standard library, and nothing of
forcerig: what it knows of the rig it reads from the folder ``forcerig schema --out DIR``
wrote (``keys.json``, ``schema/*.json``, ``ft_sensor.dbc``). It takes the place of the
rig's controller in ``forcerig run SCENARIO --external controller``::

    python external_controller.py --contract DIR --connect tcp/127.0.0.1:PORT \
        --can loopback:127.0.0.1:PORT --q-d 0,0.6,2.6,0,0.6,0 --record out.json

Its law is its own: a joint PID towards ``--q-d`` (no model of the arm: the integral
takes out gravity). It tares the sensor over CAN (FT_CMD BIAS) when it starts, answers
every joint state with a command, decodes every F/T sample the sensor sends, and writes
what it decoded to ``--record`` (JSON) for the test to hold against the rig's log.
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import cantools
import zenoh

KP = (400.0, 400.0, 200.0, 20.0, 20.0, 10.0)  # N m/rad
KV = (40.0, 40.0, 15.0, 0.6, 0.5, 0.15)  # N m s/rad
KI = (2000.0, 2000.0, 1000.0, 100.0, 100.0, 50.0)  # N m/(rad s)


class HubBus(can.BusABC):  # type: ignore[misc]
    """python-can's view of the rig's loopback CAN hub, from the record the contract gives."""

    def __init__(self, channel: str, record: dict[str, Any], **kwargs: Any) -> None:
        host, port = channel.rsplit(":", 1)
        self._rec = struct.Struct(record["struct"])
        self._version = int(record["fields"][4].split(":")[1])
        self._sock = socket.create_connection((host, int(port)), timeout=5.0)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buf = b""
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = 0x01 if msg.is_extended_id else 0
        self._sock.sendall(self._rec.pack(time.time_ns(), msg.arbitration_id, msg.dlc, flags,
                                          self._version, 0, bytes(msg.data).ljust(8, b"\0")))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._sock.settimeout(timeout)
        while len(self._buf) < self._rec.size:
            try:
                chunk = self._sock.recv(65536)
            except (TimeoutError, BlockingIOError):
                return None, False
            if not chunk:
                return None, False
            self._buf += chunk
        ts, ident, length, flags, _v, _r, data = self._rec.unpack_from(self._buf)
        self._buf = self._buf[self._rec.size:]
        return can.Message(timestamp=ts / 1e9, arbitration_id=ident, data=data[:length],
                           is_extended_id=bool(flags & 0x01), is_rx=True), False

    def shutdown(self) -> None:
        self._sock.close()
        super().shutdown()


class Controller:
    """The node: the contract's life, a PID law, and what it decoded."""

    def __init__(self, contract: Path, connect: str, can_spec: str, q_d: list[float]) -> None:
        self.doc = json.loads((contract / "keys.json").read_text())
        self.key = {k["key"]: k["key_expr"] for k in self.doc["keys"]}
        self.prefix = self.doc["prefix"]
        command_schema = json.loads((contract / self.doc["messages"]["forcerig.Command"])
                                    .read_text())
        self.command_fields = set(command_schema["required"])
        self.db = cantools.database.load_file(str(contract / self.doc["can"]["dbc"]))
        self.data_a = self.db.get_message_by_name("FT_DATA_A")
        self.data_b = self.db.get_message_by_name("FT_DATA_B")
        kind, _, where = can_spec.partition(":")
        self.bus = (can.Bus(interface="socketcan", channel=where) if kind == "socketcan"
                    else HubBus(where, self.doc["can"]["loopback_record"]))
        conf = zenoh.Config()
        for path, value in self.doc["zenoh"].items():
            conf.insert_json5(path, json.dumps([connect] if path == "connect/endpoints"
                                               else value))
        self.session = zenoh.open(conf)
        self.q_d = q_d
        self.seq = 0
        self.integral = [0.0] * 6
        self.last_step = -1
        self.sample = -1  # the newest whole F/T sample (unwrapped counter)
        self.pending_a: dict[str, float] | None = None
        self.decoded: list[dict[str, Any]] = []
        self.log: list[tuple[str, bytes]] = []
        self.log_at = time.monotonic()
        self.stop = threading.Event()
        self.started = threading.Event()

    # -- CAN ---------------------------------------------------------------------------
    def tare(self) -> None:
        cmd = self.db.get_message_by_name("FT_CMD")
        self.bus.send(can.Message(arbitration_id=cmd.frame_id, is_extended_id=False,
                                  data=cmd.encode({"FT_CMD_Code": "BIAS"})))

    def take_frames(self) -> None:
        while (msg := self.bus.recv(0.0)) is not None:
            if msg.arbitration_id == self.data_a.frame_id:
                self.pending_a = self.data_a.decode(msg.data)
            elif msg.arbitration_id == self.data_b.frame_id and self.pending_a is not None:
                b = self.data_b.decode(msg.data, decode_choices=False)
                counter = int(b["FT_Counter"])
                n = self.sample + 1
                n += (counter - n) % 256  # unwrap the 8-bit counter
                self.sample = n
                a, self.pending_a = self.pending_a, None
                self.decoded.append({"sample": n, "status": int(b["FT_Status"]),
                                     "wrench_S": [a["Tx"], a["Ty"], b["Tz"],
                                                  a["Fx"], a["Fy"], b["Fz"]]})

    # -- Zenoh -------------------------------------------------------------------------
    def publish(self, topic: str, msg: dict[str, Any], *, logged: bool = False) -> None:
        payload = json.dumps(msg, separators=(",", ":")).encode()
        self.session.put(self.key.get(topic, f"{self.prefix}/{topic}"), payload,
                         encoding=zenoh.Encoding.APPLICATION_JSON)
        if logged:
            self.log.append((topic, payload))
            if time.monotonic() - self.log_at > 0.005:
                self.flush()

    def flush(self) -> None:
        self.log_at = time.monotonic()
        if self.log:
            head = struct.Struct(self.doc["log_batch"]["struct_header"])
            batch = b"".join(head.pack(len(t.encode()), len(p)) + t.encode() + p
                             for t, p in self.log)
            self.log = []
            self.session.put(f"{self.prefix}/log/controller", batch,
                             encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)

    def event(self, kind: str, detail: str) -> None:
        self.publish("event/controller", {"node": "controller", "kind": kind,
                                          "step": self.last_step, "send_ns": time.monotonic_ns(),
                                          "severity": "info", "detail": detail})

    def on_control(self, sample: zenoh.Sample) -> None:
        cmd = json.loads(sample.payload.to_bytes())["cmd"]
        (self.started if cmd == "start" else self.stop).set()

    def on_orchestrator(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.stop.set()

    # -- the law -------------------------------------------------------------------------
    def answer(self, state: dict[str, Any], recv_ns: int) -> None:
        dt = state["t"] / state["step"] if state["step"] else 0.0
        tau = []
        for i in range(6):
            e = self.q_d[i] - state["q"][i]
            self.integral[i] += e * dt
            tau.append(KP[i] * e - KV[i] * state["dq"][i] + KI[i] * self.integral[i])
        cmd = {"step": state["step"], "seq": self.seq, "send_ns": time.monotonic_ns(),
               "tau": tau, "state_seq": state["seq"], "state_recv_ns": recv_ns,
               "ft_sample": self.sample, "ft_recv_ns": 0, "ft_stale": self.sample < 0,
               "err": [self.q_d[i] - state["q"][i] for i in range(6)], "status": "ok",
               "tick": state["step"]}
        assert set(cmd) == self.command_fields, "the Command schema's fields"
        self.seq += 1
        self.last_step = state["step"]
        self.publish("controller/command", cmd, logged=True)

    def run(self, start_timeout: float = 60.0) -> int:
        states = self.session.declare_subscriber(self.key["plant/state"],
                                                 zenoh.handlers.FifoChannel(1 << 14))
        control = self.session.declare_subscriber(self.key["control"], self.on_control)
        orch = self.session.liveliness().declare_subscriber(
            self.key["alive/orchestrator"], self.on_orchestrator, history=True)
        token = self.session.liveliness().declare_token(f"{self.prefix}/alive/controller")
        try:
            if not self.started.wait(start_timeout):
                print("external controller: no start", file=sys.stderr)
                return 1
            self.tare()
            while not self.stop.is_set():
                sample = states.try_recv()
                if sample is None:
                    time.sleep(0.0001)
                    continue
                self.take_frames()
                self.answer(json.loads(sample.payload.to_bytes()), time.monotonic_ns())
            self.take_frames()
            self.event("done", "finished normally")
            self.flush()
            self.publish("stats", {"node": "controller", "send_ns": time.monotonic_ns(),
                                   "counters": {"sent_controller_command": self.seq},
                                   "values": {}})
            self.wait_recorded()
            return 0
        finally:
            token.undeclare()
            for sub in (states, control, orch):
                sub.undeclare()
            self.session.close()
            self.bus.shutdown()

    def wait_recorded(self, timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for reply in self.session.get(self.key["recorder/seen"], timeout=0.5):
                if reply.ok is not None:
                    seen = json.loads(reply.ok.payload.to_bytes())
                    if "controller" in seen["stats"] and \
                            seen["topics"].get("controller/command", 0) >= self.seq:
                        return
            time.sleep(0.01)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--contract", type=Path, required=True, help="forcerig schema --out DIR")
    ap.add_argument("--connect", required=True, help="the rig's Zenoh endpoint")
    ap.add_argument("--can", required=True, help="socketcan:IFACE or loopback:HOST:PORT")
    ap.add_argument("--q-d", required=True, help="set point, 6 comma-separated rad")
    ap.add_argument("--record", type=Path, required=True, help="JSON: what was decoded")
    args = ap.parse_args()
    node = Controller(args.contract, args.connect, args.can,
                      [float(x) for x in args.q_d.split(",")])
    code = node.run()
    args.record.write_text(json.dumps({
        "commands": node.seq, "samples": node.decoded,
        "forcerig_imported": sorted(m for m, mod in sys.modules.items()
                                    if m.split(".")[0] == "forcerig" and mod is not None),
    }))
    return code


if __name__ == "__main__":
    sys.exit(main())
