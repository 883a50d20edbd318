"""Foxglove's view of a run, read by readers that are not the ones that wrote it.

The log's Foxglove channels are written by foxglove-sdk (protobuf, its own schemas); here
they are decoded by Google's protobuf from the FileDescriptorSet stored in the file, the
JSON channels validated by ``jsonschema``, the CAN frames decoded by cantools from the DBC
attached to the log, the arm's frames held against where DART put the tool tip, and the
live server read by a plain WebSocket client (``websockets``) speaking Foxglove's protocol.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import re
import statistics
import struct
import threading
import time
import tracemalloc
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import can
import cantools
import jsonschema
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import JointState, pack_log
from forcerig.controller.arm_model import ArmModel
from forcerig.errors import ConfigError, RigError
from forcerig.plant.make_urdf import URDF_PATH
from forcerig.rig import scenario
from forcerig.rig.launch.orchestrator import Orchestrator
from forcerig.rig.recording import viz
from forcerig.rig.recording.liveview import LiveServer, parse_address
from forcerig.rig.recording.recorder import Recorder, add_view

# -- what Foxglove's JSON Schema parser takes ------------------------------------------------
#: The rules of Foxglove's JSON Schema parser (``parseJsonSchema`` of its mcap-support
#: package), which turns a channel's schema into the fields it plots: the root and every
#: nested object is ``"type": "object"`` with ``properties`` (it iterates them: without,
#: the whole channel is refused -- forcerig.Stats' dict fields were); a field is boolean,
#: string (no contentEncoding but base64), number, integer, object, or an array whose
#: ``items`` are one of those but an array; a ``oneOf`` only of numeric constants; no
#: ``null``, no list of types, no ``$ref``.
SCALARS = {"boolean", "string", "number", "integer"}


def foxglove_parsable(node: dict[str, Any], where: str = "$") -> list[str]:
    """What in a JSON Schema object Foxglove's parser would refuse (empty: nothing)."""
    if node.get("type") != "object":
        return [f"{where}: type {node.get('type')!r}, not an object"]
    if not isinstance(node.get("properties"), dict):
        return [f"{where}: object without properties"]
    bad = []
    for name, f in node["properties"].items():
        at = f"{where}.{name}"
        if "$ref" in f or "anyOf" in f:
            bad.append(f"{at}: $ref/anyOf")
        elif "oneOf" in f:
            if not all(isinstance(a.get("const"), int | float) for a in f["oneOf"]):
                bad.append(f"{at}: oneOf of non-numbers")
        elif f.get("type") == "object":
            bad += foxglove_parsable(f, at)
        elif f.get("type") == "array":
            item = f.get("items", {})
            if item.get("type") == "object":
                bad += foxglove_parsable(item, at + "[]")
            elif str(item.get("type")) not in SCALARS or "contentEncoding" in item:
                bad.append(f"{at}[]: items {item!r}")
        elif not isinstance(f.get("type"), str) or f["type"] not in SCALARS:
            bad.append(f"{at}: type {f.get('type')!r}")
        elif f.get("contentEncoding", "base64") != "base64":
            bad.append(f"{at}: contentEncoding {f['contentEncoding']!r}")
    return bad


def test_the_parser_rules_refuse_what_foxglove_refuses() -> None:
    ok = {"type": "object", "properties": {"a": {"type": "array", "items": {"type": "number"}}}}
    assert foxglove_parsable(ok) == []
    assert foxglove_parsable({"type": "object", "properties": {
        "d": {"type": "object", "additionalProperties": {"type": "integer"}}}}) == [
        "$.d: object without properties"]
    assert foxglove_parsable({"type": "object", "properties": {
        "m": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "n": {"type": ["number", "null"]}}}) != []


@pytest.mark.parametrize("kind", [*schema.TOPICS.values(), schema.CanFrame, schema.WrenchViz,
                                  schema.LoopViz], ids=lambda k: k.TYPE)
def test_every_json_schema_is_one_foxglove_parses(kind: type[schema.Message]) -> None:
    s = kind.json_schema()
    jsonschema.Draft202012Validator.check_schema(s)
    assert foxglove_parsable(s) == []


# -- the arm's frames -------------------------------------------------------------------------
def test_the_urdf_frames_put_the_tip_where_the_controllers_model_does() -> None:
    """Two models of one arm: the URDF the plant loads (through rig.viz) and the DH model
    of the controller, at random joint positions."""
    joints, visuals = viz.parse_urdf(URDF_PATH.read_text())
    assert sum(j.revolute for j in joints) == 6 and visuals
    model = ArmModel()
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-2.5, 2.5, 6)
        T = viz.world_poses(viz.joint_transforms(joints, list(q)))["tool"]
        R, tip = model.tip_pose(q)
        assert np.allclose((T @ [*viz.TIP_OFFSET, 1.0])[:3], tip, atol=1e-12)
        assert np.allclose(T[:3, :3], R, atol=1e-12)


def rotation(x: float, y: float, z: float, w: float) -> np.ndarray:
    """The rotation matrix of a unit quaternion (x, y, z, w), written out independently."""
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_quaternions_turn_back_into_their_rotations() -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        R = viz._rpy(*rng.uniform(-np.pi, np.pi, 3))
        x, y, z, w = viz.quaternion(R)
        assert abs(x * x + y * y + z * z + w * w - 1) < 1e-12
        assert np.allclose(rotation(x, y, z, w), R, atol=1e-12)


def test_a_bad_urdf_is_named() -> None:
    with pytest.raises(Exception, match=r"arm\.urdf: not XML"):
        viz.parse_urdf("<robot", "arm.urdf")
    with pytest.raises(Exception, match="type 'prismatic'; allowed"):
        viz.parse_urdf('<robot><joint name="j" type="prismatic"><parent link="a"/>'
                       '<child link="b"/></joint></robot>', "arm.urdf")


# -- the recorder's time base ---------------------------------------------------------------
def _state(step: int, send_ns: int) -> bytes:
    return JointState(step=step, t=step * 1e-3, seq=step, send_ns=send_ns, q=[0.0] * 6,
                      dq=[0.0] * 6, tau=[0.0] * 6, cmd_step=step - 1, cmd_seq=-1,
                      cmd_recv_ns=0, mode="run").to_json()


def test_lockstep_log_time_is_the_simulations_and_can_frames_go_to_their_step(
        tmp_path: Path) -> None:
    """Lockstep: log_time = start + step * dt whatever the wall clock did; publish_time is
    when the recorder got it; a CAN frame is put at the step of the state sent before it."""
    rec = Recorder(tmp_path / "r.mcap", clock="lockstep", dt=0.002)
    t0 = rec._t0
    base = time.monotonic_ns()
    wall = time.time_ns() - time.monotonic_ns()
    # states 0..2 sent 50 ms apart on the wall clock (a slow lockstep run)
    rec.on_zenoh(schema.key("log/plant"), pack_log(
        [("plant/state", _state(k, base + k * 50_000_000)) for k in range(2)]))
    frame = can.Message(arbitration_id=0x1B0, data=b"\x01", is_extended_id=False,
                        timestamp=(base + 60_000_000 + wall) / 1e9)  # after state 1
    rec.on_can(frame, base + 70_000_000, "loopback")
    rec.on_zenoh(schema.key("log/plant"), pack_log([("plant/state", _state(2, base +
                                                                          100_000_000))]))
    rec.close()
    with (tmp_path / "r.mcap").open("rb") as f:
        got = {(c.topic, m.sequence): (m.log_time, m.publish_time)
               for _, c, m in make_reader(f).iter_messages()}
    assert [got[("forcerig/plant/state", k)][0] - t0 for k in range(3)] == [0, 2_000_000,
                                                                           4_000_000]
    assert got[("can/loopback", 0)][0] - t0 == 2_000_000  # the step of state 1
    assert all(pub != log for log, pub in got.values())


# -- a real run, in each clock, read independently ----------------------------------------
def _protobuf_classes(summary: Any) -> dict[int, Any]:
    out = {}
    for sid, sc in summary.schemas.items():
        if sc.encoding != "protobuf":
            continue
        fds = descriptor_pb2.FileDescriptorSet.FromString(sc.data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        out[sid] = message_factory.GetMessageClass(pool.FindMessageTypeByName(sc.name))
    return out


def read_independently(path: Path) -> dict[str, Any]:
    """Every record of a log decoded without forcerig or foxglove-sdk: JSON validated
    against its schema, protobuf decoded from the file's own descriptors."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        classes = _protobuf_classes(summary)
        json_schemas = {sid: json.loads(sc.data) for sid, sc in summary.schemas.items()
                        if sc.encoding == "jsonschema"}
        attachments = {a.name: (a.media_type, a.data) for a in reader.iter_attachments()}
        topics: dict[str, list[tuple[int, int, Any]]] = {}
        validated: set[str] = set()
        for sc, ch, m in reader.iter_messages(log_time_order=False):
            if sc.encoding == "protobuf":
                msg = classes[sc.id].FromString(m.data)
            else:
                assert ch.message_encoding == "json" and sc.encoding == "jsonschema"
                msg = json.loads(m.data)
                if ch.topic not in validated:
                    jsonschema.validate(msg, json_schemas[sc.id])
                    validated.add(ch.topic)
            topics.setdefault(ch.topic, []).append((m.log_time, m.publish_time, msg))
    for sc in summary.schemas.values():
        if sc.encoding == "jsonschema":
            assert foxglove_parsable(json.loads(sc.data)) == [], sc.name
    schemas = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
               for c in summary.channels}
    return {"topics": topics, "attachments": attachments, "schemas": schemas}


def _check_foxglove_view(log: dict[str, Any], scen: scenario.Scenario,
                         pressing: bool = True) -> None:
    """The arm in 3D, the events, the wrench, and decodable CAN, from the log alone.
    ``pressing``: the run surely reached the surface (a lockstep run; a realtime one on a
    saturated machine may still be approaching at its end)."""
    t = log["topics"]
    assert log["schemas"]["forcerig/viz/tf"] == "foxglove.FrameTransforms"
    assert log["schemas"]["forcerig/viz/scene"] == "foxglove.SceneUpdate"
    assert log["schemas"]["forcerig/viz/log"] == "foxglove.Log"
    # the transforms: every link, the tool, the sensor frame, the tip and the surface
    frames = {(tf.parent_frame_id, tf.child_frame_id) for tf in t["forcerig/viz/tf"][0][2]
              .transforms}
    assert {c for _, c in frames} >= {"base", *(f"link{i}" for i in range(1, 7)), "tool",
                                      "ft_sensor", "tip", "surface"}
    # ... that put the tip where DART did (PlantTruth.tip_W), at the same step
    truth = {m["step"]: m for _, _, m in t["forcerig/plant/truth"]}
    states = {lt: m for lt, _, m in t["forcerig/plant/state"]}
    every = round(1 / (scen.run.viz_rate * scen.run.dt))
    assert len(t["forcerig/viz/tf"]) == pytest.approx(len(truth) / every, abs=2)
    for lt, _, msg in t["forcerig/viz/tf"][::10]:
        T: dict[str, np.ndarray] = {"world": np.eye(4)}
        for tf in msg.transforms:
            q = tf.rotation
            M = np.eye(4)
            M[:3, :3] = rotation(q.x, q.y, q.z, q.w)
            M[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
            T[tf.child_frame_id] = T[tf.parent_frame_id] @ M
        step = states[lt]["step"]  # the state this frame was drawn from has its log_time
        assert np.allclose(T["tip"][:3, 3], truth[step]["tip_W"], atol=1e-9)
    # the scene: the arm's primitives on its link frames, the surface, the force arrow
    ents = {e.id: e for _, _, su in t["forcerig/viz/scene"] for e in su.entities}
    assert {"arm/link2", "arm/tool", "surface", "wrench"} <= set(ents)
    assert ents["arm/link2"].frame_locked and ents["arm/link2"].cylinders
    # events in the Log panel, one line each, with the node as its name
    events = [m for topic, rs in t.items() if topic.startswith("forcerig/event/")
              for _, _, m in rs]
    lines = [m for _, _, m in t["forcerig/viz/log"]]
    assert len(lines) == len(events) > 0
    assert {m.name for m in lines} == {e["node"] for e in events}
    # the wrench to plot: f_des where the law has one, and the arm pressing on the surface
    wrench = [m for _, _, m in t["forcerig/viz/wrench"]]
    assert {m["f_des"] for m in wrench} == {scen.controller.f_des}
    if pressing:
        assert max(m["f_n_true"] for m in wrench) > 1.0
    # the attachments: the URDF parses, and the DBC decodes the log's CAN frames into the
    # counts the sensor said it sent
    assert ET.fromstring(log["attachments"]["puma560.urdf"][1]).get("name") == "puma560"
    db = cantools.database.load_string(log["attachments"]["ft_sensor.dbc"][1].decode(),
                                       database_format="dbc")
    can_topic = next(k for k in t if k.startswith("can/"))
    decoded = [db.decode_message(f["arbitration_id"], bytes(f["data"]))
               for _, _, f in t[can_topic][:40]]
    assert decoded and all(isinstance(d, dict) and d for d in decoded)


def _run(scen: scenario.Scenario, out: Path, live: LiveServer | None = None) -> None:
    orch = Orchestrator(scen, out, progress=False)
    orch.live = live
    res = orch.run()
    assert res.ok, res.failure


SHORT = {"run.duration": 1.0}


@pytest.mark.slow
def test_a_lockstep_log_opens_as_foxglove_reads_it(tmp_path: Path, no_leftovers: None) -> None:
    scen = scenario.load("demo", {**SHORT, "run.clock": "lockstep"})
    _run(scen, tmp_path / "lock.mcap")
    log = read_independently(tmp_path / "lock.mcap")
    _check_foxglove_view(log, scen)
    # the time axis is the simulation's: the plant's states exactly dt apart; every
    # record's publish_time (when the recorder got it) is its own
    lt = [r[0] for r in log["topics"]["forcerig/plant/state"]]
    assert {b - a for a, b in itertools.pairwise(lt)} == {round(scen.run.dt * 1e9)}
    cmds = {m["step"]: lt_ for lt_, _, m in log["topics"]["forcerig/controller/command"]}
    states = {m["step"]: lt_ for lt_, _, m in log["topics"]["forcerig/plant/state"]}
    assert all(cmds[k] == states[k] for k in cmds)  # a command sits at its state's step
    # the docs' picture comes from such a log: the arm pressing, drawn
    png, step = viz.picture(tmp_path / "lock.mcap", tmp_path / "arm.png")
    assert png.stat().st_size > 10_000
    truth = {m["step"]: m for _, _, m in log["topics"]["forcerig/plant/truth"]}
    assert truth[step]["in_contact"]


@pytest.mark.slow
def test_viz_rate_zero_writes_the_rigs_channels_only(tmp_path: Path, no_leftovers: None) -> None:
    scen = scenario.load("III-1", {"run.duration": 0.2, "run.viz_rate": 0})
    _run(scen, tmp_path / "plain.mcap")
    log = read_independently(tmp_path / "plain.mcap")
    assert not [t for t in log["topics"] if "/viz/" in t]
    assert set(log["attachments"]) == {"puma560.urdf", "ft_sensor.dbc"}


class FoxgloveClient:
    """A minimal client of Foxglove's WebSocket protocol (``websockets``, not the SDK):
    it subscribes to the topics asked for and counts the messages it gets."""

    def __init__(self, url: str, topics: set[str]) -> None:
        self.url, self.topics = url, topics
        self.advertised: dict[str, dict[str, Any]] = {}
        self.got: dict[str, list[tuple[int, bytes]]] = {}
        self.error = ""
        self._stop = threading.Event()
        self.thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)
        self.thread.start()

    async def _main(self) -> None:
        import websockets

        by_sub: dict[int, str] = {}
        retries = 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not self._stop.is_set():
            try:
                ws = await websockets.connect(self.url, subprotocols=[
                    websockets.Subprotocol("foxglove.sdk.v1"),
                    websockets.Subprotocol("foxglove.websocket.v1")])
                break
            except OSError:
                await asyncio.sleep(0.1)
        else:
            self.error = "never connected"
            return
        async with ws:
            while not self._stop.is_set():
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    return
                if isinstance(raw, str):
                    msg = json.loads(raw)
                    if msg.get("op") == "advertise":
                        subs = []
                        for ch in msg["channels"]:
                            self.advertised[ch["topic"]] = ch
                            if ch["topic"] in self.topics:
                                sid = len(by_sub) + 1
                                by_sub[sid] = ch["topic"]
                                subs.append({"id": sid, "channelId": ch["id"]})
                        if subs:
                            await ws.send(json.dumps({"op": "subscribe",
                                                      "subscriptions": subs}))
                    # the SDK's server may advertise a channel to a client a moment before
                    # it takes subscriptions to it ("Unknown channel ID: N"): ask again
                    unknown = re.search(r"Unknown channel ID: (\d+)", msg.get("message", ""))
                    if msg.get("op") == "status" and unknown and retries < 20:
                        retries += 1
                        cid = int(unknown.group(1))
                        topic = next((t for t, c in self.advertised.items() if c["id"] == cid),
                                     None)
                        if topic in self.topics:
                            await asyncio.sleep(0.05)
                            sid = len(by_sub) + 1
                            by_sub[sid] = topic
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                                {"id": sid, "channelId": cid}]}))
                elif raw[0] == 1:  # message data: opcode, subscription, log time, payload
                    sid, log_time = struct.unpack_from("<IQ", raw, 1)
                    self.got.setdefault(by_sub[sid], []).append((log_time, raw[13:]))

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)


@pytest.mark.slow
def test_a_realtime_run_is_served_live_and_its_log_has_the_senders_time(
        tmp_path: Path, no_leftovers: None) -> None:
    scen = scenario.load("demo", {"run.duration": 2.5, "run.clock": "realtime"})
    live = LiveServer("127.0.0.1", 0)
    wanted = {"forcerig/plant/state", "forcerig/viz/tf", "forcerig/viz/log", "can/loopback"}
    client = FoxgloveClient(live.address, wanted)
    try:
        _run(scen, tmp_path / "rt.mcap", live)
    finally:
        client.stop()
        live.stop()
    assert not client.error, client.error
    # the client saw the run as it went: the rig's channels, CAN, and Foxglove's view
    assert wanted <= set(client.advertised), sorted(client.advertised)
    assert client.advertised["forcerig/viz/tf"]["schemaName"] == "foxglove.FrameTransforms"
    # (a subscriber gets what is sent after it subscribes: the events, most at the start,
    # may all be before; the per-step channels are not)
    streams = wanted - {"forcerig/viz/log"}
    assert streams <= set(client.got), {k: len(v) for k, v in client.got.items()}
    # in order; how many depends on how fast this test's client reads (the server drops
    # a slow client's oldest, by design: it never holds the rig up)
    steps = [json.loads(d)["step"] for _, d in client.got["forcerig/plant/state"]]
    assert steps == sorted(set(steps)) and len(steps) >= 10, steps[:20]
    log = read_independently(tmp_path / "rt.mcap")
    _check_foxglove_view(log, scen, pressing=False)
    # the time axis is the sender's clock: the plant's states ~dt apart (its loop's
    # period), not bunched as they reached the recorder in batches
    lt = [r[0] for r in log["topics"]["forcerig/plant/state"]]
    med = statistics.median(b - a for a, b in itertools.pairwise(lt))
    assert med == pytest.approx(scen.run.dt * 1e9, rel=0.2)
    # and the live server's log times are the log's
    served = dict(client.got["forcerig/plant/state"])
    in_log = {r[0] for r in log["topics"]["forcerig/plant/state"]}
    assert set(served) <= in_log


@pytest.mark.slow
def test_a_realtime_run_not_watched_gets_its_view_after_the_run(
        tmp_path: Path, no_leftovers: None) -> None:
    """Drawing the arm would cost a realtime run's loops CPU: without a live viewer the view
    is written into the finished log (rig.recorder.add_view), the same as during a run."""
    scen = scenario.load("demo", {"run.duration": 2.5, "run.clock": "realtime"})
    _run(scen, tmp_path / "rt.mcap")
    log = read_independently(tmp_path / "rt.mcap")
    _check_foxglove_view(log, scen, pressing=False)
    assert not (tmp_path / "rt.mcap.view-tmp").exists()
    # each view record sits at the time of the state it was drawn from
    states = {lt for lt, _, _ in log["topics"]["forcerig/plant/state"]}
    assert {lt for lt, _, _ in log["topics"]["forcerig/viz/tf"]} <= states


class _NoView:
    """A view that draws nothing: add_view's copy alone."""

    prefix = "forcerig"

    def feed(self, topic: str, payload: bytes, log_ns: int) -> list[Any]:
        return []


def _long_log(path: Path, n: int) -> None:
    from mcap.writer import CompressionType, Writer

    with path.open("wb") as f:
        w = Writer(f, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        sid = w.register_schema("forcerig.JointState", "jsonschema", b"{}")
        cid = w.register_channel("forcerig/plant/state", "json", sid)
        for k in range(n):
            w.add_message(cid, k, json.dumps({"step": k, "pad": "x" * 180}).encode(), k, k)
        w.add_metadata("forcerig", {"prefix": "forcerig"})
        w.finish()


def test_the_view_is_added_a_chunk_at_a_time_and_never_to_a_damaged_log(
        tmp_path: Path) -> None:
    """A 20-minute realtime run's view took 5.7 GB when the copy read the log with mcap's
    ``iter_messages(log_time_order=False)``, which queues every message of the file before
    it gives the first. The copy streams: here a log of ~20 MB of messages is copied
    holding under 6 MB at once (2.6 MB measured; the queued copy held 59.5 MB), everything
    kept in order; a log whose end does not read is refused and left as it is."""
    path = tmp_path / "long.mcap"
    n = 100_000
    _long_log(path, n)
    tracemalloc.start()
    try:
        add_view(path, _NoView())  # type: ignore[arg-type]
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 6_000_000, f"the copy held {peak / 1e6:.1f} MB at once"
    with path.open("rb") as f:
        reader = make_reader(f)
        steps = [json.loads(m.data)["step"] for _, _, m in reader.iter_messages()]
        assert steps == list(range(n))
        assert {m.name for m in reader.iter_metadata()} == {"forcerig"}
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-5000])
    before = cut.read_bytes()
    with pytest.raises(RigError, match="not copied with its view"):
        add_view(cut, _NoView())  # type: ignore[arg-type]
    assert cut.read_bytes() == before and not (tmp_path / "cut.mcap.view-tmp").exists()


def test_the_live_address_is_checked() -> None:
    assert parse_address("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_address("[::1]:0") == ("::1", 0)
    for bad in ("localhost:8765", "127.0.0.1", "127.0.0.1:70000"):
        with pytest.raises(ConfigError, match=r"option\.foxglove"):  # the CLI: --foxglove
            parse_address(bad)
    with pytest.raises(ConfigError, match="not a loopback address"):
        parse_address("192.0.2.1:8765")
    assert parse_address("192.0.2.1:8765", allow_remote=True) == ("192.0.2.1", 8765)


def test_the_layout_in_docs_is_the_one_the_code_makes(tmp_path: Path) -> None:
    """docs/foxglove-layout.json opens the log's topics: regenerate it with
    ``python -m forcerig.rig.recording.viz`` when they change."""
    assert viz.main(["layout", "-o", str(tmp_path / "l.json")]) == 0
    repo = Path(__file__).resolve().parents[1]
    made = json.loads((tmp_path / "l.json").read_text())
    assert json.loads((repo / viz.LAYOUT_PATH).read_text()) == made
    text = json.dumps(made)
    for topic in ("viz/scene", "viz/wrench", "viz/loop", "viz/log"):
        assert f"forcerig/{topic}" in text
