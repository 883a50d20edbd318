"""A run's log as a ROS 2 bag: rosbag2 with MCAP storage, CDR messages and ``ros2msg``
schemas, which ``ros2 bag play``, rviz and PlotJuggler's ROS 2 loader read.

The rig's own log is JSON and Foxglove protobuf, which ROS 2 tools do not read. Here each
message becomes the standard ROS 2 type a ROS user would have recorded, written with
``rosbags`` (the field's pure-Python reader and writer of rosbag2):

==========================  ===================================  ===========================
topic                       type                                 from
==========================  ===================================  ===========================
``/joint_states``           sensor_msgs/msg/JointState           plant/state: q, dq, tau
``/tf``                     tf2_msgs/msg/TFMessage               plant/state: each joint's
                                                                 transform (the URDF's)
``/robot_description``      std_msgs/msg/String (latched)        the log's URDF attachment
``/ft_sensor/wrench``       geometry_msgs/msg/WrenchStamped      sensor/sample: as measured
``/ft_sensor/wrench_true``  geometry_msgs/msg/WrenchStamped      plant/truth: the true one
``/can/rx``                 can_msgs/msg/Frame                   every CAN frame, as
                                                                 ros2_socketcan publishes
``/controller/command``     std_msgs/msg/Float64MultiArray       controller/command: tau
``/controller/f_des``       std_msgs/msg/Float64 (latched)       the scenario's f_des
``/plant/loop_delay``       std_msgs/msg/Int32                   plant/state: steps between
                                                                 a state and the command
                                                                 applied after it
==========================  ===================================  ===========================

``can_msgs/msg/Frame`` is not in rosbags' stock type store: it is registered from its
``.msg`` definition (:data:`CAN_FRAME_MSG`, ros2_socketcan's), which the bag then carries.
Every stamp -- the bag's and each header's -- is the record's ``log_time``: in lockstep
the simulation's time base, so the bag plays at simulated time.

The log is read front to back, a message at a time (nothing of it is held). It must be
a finished forcerig log: anything else is a RigError, and the bag is written to a
folder beside the target that becomes the target only once it is complete.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from forcerig.bus.wire import schema
from forcerig.errors import RigError

#: ros2_socketcan's can_msgs/msg/Frame
CAN_FRAME_MSG = """\
std_msgs/Header header
uint32 id
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data
"""

FT_FRAME = "ft_sensor"  # the wrenches' frame id
URDF_ATTACHMENT = "puma560.urdf"  # the PUMA's; any arm's log attaches its NAME.urdf


class Ros2Bag(msgspec.Struct, frozen=True):
    """What an export wrote: the bag's folder and its messages by topic."""

    path: str
    counts: dict[str, int]


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(CAN_FRAME_MSG, "can_msgs/msg/Frame"))
    return ts


def _scan(path: Path) -> tuple[dict[str, dict[str, str]], str, int]:
    """A finished log's metadata, its URDF and its message count (from its summary and
    attachment index); RigError for anything else, naming the file and what is wrong."""
    from mcap.reader import make_reader

    from forcerig.rig.metrics.analysis import Records

    Records(path)  # refuses a file that is not an MCAP log, with what it starts with
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError("no summary")
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            urdf = next((a.data.decode() for a in reader.iter_attachments()
                         if a.name.endswith(".urdf")), "")
            total = summary.statistics.message_count if summary.statistics else 0
    except Exception as exc:  # an unfinished or damaged log: refused as a whole
        raise RigError(f"{path}: not a finished log ({type(exc).__name__}: {exc}); "
                       f"forcerig recover {path} writes a finished copy to export") from exc
    if "scenario" not in meta.get("forcerig", {}):
        raise RigError(f"{path}: no run's scenario in it: not a forcerig log")
    return meta, urdf, total


PROGRESS_EVERY = 100_000  # messages between two progress calls


class _Messages:
    """The ROS 2 messages of the rig's, built with one type store's classes."""

    def __init__(self, ts: Any, urdf: str) -> None:
        from rosbags.interfaces import (
            Qos,
            QosDurability,
            QosHistory,
            QosLiveliness,
            QosReliability,
            QosTime,
        )

        from forcerig.rig.recording.viz import joint_transforms, parse_urdf, quaternion

        self._transforms, self._quaternion = joint_transforms, quaternion  # once, not a state
        self.T = ts.types
        self.joints = parse_urdf(urdf, URDF_ATTACHMENT)[0] if urdf else []
        self.names = ([j.name for j in self.joints if j.revolute]
                      or [f"joint_{i + 1}" for i in range(6)])
        zero = QosTime(0, 0)
        #: as ``ros2 bag`` records a latched topic: the last message kept for a late reader
        self.latched = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE,
                           QosDurability.TRANSIENT_LOCAL, zero, zero, QosLiveliness.AUTOMATIC,
                           zero, False)

    def header(self, ns: int, frame: str = "") -> Any:
        T = self.T
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
            frame_id=frame)

    def vec(self, v: Any) -> Any:
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def wrench(self, ns: int, w6: list[float]) -> Any:
        """A WrenchStamped in the sensor's frame from the rig's [Tx, Ty, Tz, Fx, Fy, Fz]."""
        T = self.T
        return T["geometry_msgs/msg/WrenchStamped"](
            header=self.header(ns, FT_FRAME),
            wrench=T["geometry_msgs/msg/Wrench"](force=self.vec(w6[3:]),
                                                 torque=self.vec(w6[:3])))

    def joint_state(self, ns: int, st: schema.JointState) -> Any:
        return self.T["sensor_msgs/msg/JointState"](
            header=self.header(ns), name=self.names, position=np.asarray(st.q, np.float64),
            velocity=np.asarray(st.dq, np.float64), effort=np.asarray(st.tau, np.float64))

    def tf(self, ns: int, q: list[float]) -> Any:
        """Every joint's transform, parent to child, at ``q`` (the URDF's, as the Foxglove
        view draws the arm)."""
        T, quaternion = self.T, self._quaternion
        return T["tf2_msgs/msg/TFMessage"](transforms=[
            T["geometry_msgs/msg/TransformStamped"](
                header=self.header(ns, parent), child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=self.vec(M[:3, 3]),
                    rotation=T["geometry_msgs/msg/Quaternion"](*quaternion(M[:3, :3]))))
            for parent, child, M in self._transforms(self.joints, q)])

    def command(self, cm: schema.Command) -> Any:
        T = self.T
        return T["std_msgs/msg/Float64MultiArray"](
            layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
            data=np.asarray(cm.tau, np.float64))

    def can(self, ns: int, fr: schema.CanFrame) -> Any:
        data = np.zeros(8, np.uint8)
        data[:min(len(fr.data), 8)] = fr.data[:8]
        return self.T["can_msgs/msg/Frame"](
            header=self.header(ns, fr.channel), id=fr.arbitration_id, is_rtr=False,
            is_extended=fr.is_extended_id, is_error=False, dlc=fr.dlc, data=data)


def export_ros2(log: Path, out: Path, progress: Callable[[int, int], None] | None = None
                ) -> Ros2Bag:
    """Write the rosbag2 of the forcerig log ``log`` to the folder ``out`` (which must not
    exist); ``progress(n, total)`` is called every PROGRESS_EVERY messages read. Nothing
    is left at ``out`` (nor beside it) if it fails."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from forcerig.rig import scenario as scen_mod

    if out.exists():
        raise RigError(f"{out}: exists already; give another -o (a bag is never overwritten)")
    meta, urdf, total = _scan(log)
    scen = scen_mod.from_json(meta["forcerig"]["scenario"])
    prefix = meta["forcerig"].get("prefix", schema.PREFIX)
    ts = _typestore()
    make = _Messages(ts, urdf)
    out.parent.mkdir(parents=True, exist_ok=True)
    # written in a folder of its own beside the target, which it becomes when complete
    # (rosbag2 names its file after its folder: OUT/OUT.mcap)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    counts: dict[str, int] = {}
    try:
        bag = work / out.name
        with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conns: dict[str, Any] = {}

            def put(topic: str, msg: Any, ns: int, qos: Any = None) -> None:
                c = conns.get(topic)
                if c is None:
                    c = conns[topic] = w.add_connection(
                        topic, msg.__msgtype__, typestore=ts,
                        offered_qos_profiles=[qos] if qos is not None else [])
                w.write(c, ns, ts.serialize_cdr(msg, msg.__msgtype__))
                counts[topic] = counts.get(topic, 0) + 1

            started = False
            for n, (topic, ns, data) in enumerate(_messages(log), 1):
                if progress is not None and n % PROGRESS_EVERY == 0:
                    progress(n, total)
                if not started:  # the latched ones, at the bag's start
                    started = True
                    if urdf:
                        put("/robot_description", make.T["std_msgs/msg/String"](data=urdf),
                            ns, make.latched)
                    put("/controller/f_des", make.T["std_msgs/msg/Float64"](
                        data=float(scen.controller.f_des)), ns, make.latched)
                name = topic[len(prefix) + 1:] if topic.startswith(prefix + "/") else topic
                if name == schema.STATE:
                    st = _DECODE[schema.STATE](data)
                    put("/joint_states", make.joint_state(ns, st), ns)
                    if make.joints:
                        put("/tf", make.tf(ns, st.q), ns)
                    if st.cmd_step >= 0:  # the state reports the command of step - 1
                        put("/plant/loop_delay", make.T["std_msgs/msg/Int32"](
                            data=st.step - 1 - st.cmd_step), ns)
                elif name == schema.TRUTH:
                    put("/ft_sensor/wrench_true",
                        make.wrench(ns, _DECODE[schema.TRUTH](data).wrench_S), ns)
                elif name == schema.SAMPLE:
                    put("/ft_sensor/wrench",
                        make.wrench(ns, _DECODE[schema.SAMPLE](data).wrench_S), ns)
                elif name == schema.COMMAND:
                    put("/controller/command", make.command(_DECODE[schema.COMMAND](data)),
                        ns)
                elif topic.startswith("can/"):
                    put("/can/rx", make.can(ns, _DECODE["can"](data)), ns)
        bag.rename(out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    shutil.rmtree(work, ignore_errors=True)
    return Ros2Bag(path=str(out), counts=counts)


#: the rig's messages the bag is made of, decoded into the schema's types
_DECODE: dict[str, Callable[[bytes], Any]] = {
    **{t: msgspec.json.Decoder(t.type).decode for t in (
        schema.STATE, schema.TRUTH, schema.COMMAND, schema.SAMPLE)},
    "can": msgspec.json.Decoder(schema.CanFrame).decode}


def _messages(log: Path) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time, JSON) of every message of the log's JSON channels, front to back;
    RigError if the log does not read to its end."""
    from mcap.records import Channel, Message

    from forcerig.rig.metrics.analysis import Records

    records = Records(log)
    channels: dict[int, str] = {}
    for rec in records:
        if isinstance(rec, Channel):
            if rec.message_encoding == "json":
                channels[rec.id] = rec.topic
        elif isinstance(rec, Message) and rec.channel_id in channels:
            yield channels[rec.channel_id], rec.log_time, rec.data
    if records.damage:
        raise RigError(f"{log}: {records.damage}; forcerig recover {log} writes a finished "
                       "copy to export")
