"""Foxglove's view of a run: the arm in 3D, the events as log lines, the wrench to plot.

The rig's own channels are JSON with JSON Schemas, which Foxglove plots but cannot draw.
This module turns the records the recorder writes into Foxglove's standard messages,
written beside them (``<prefix>/viz/...``) in the log and on the live server:

- ``viz/tf`` -- ``foxglove.FrameTransforms``: world -> base -> link1..link6 -> tool (the
  F/T sensor frame, ``ft_sensor``, and the ``tip``), from each plant state's q through the
  URDF the plant loads (``plant/puma560.urdf``), and world -> ``surface``, moved by the
  surface's displacement; decimated to ``rate_hz`` (100 Hz by default: Foxglove plays it
  smoothly, and 1 kHz would be 10x the bytes for nothing the eye sees);
- ``viz/scene`` -- ``foxglove.SceneUpdate``: the URDF's visuals as primitives locked to the
  link frames, the surface as a thin box (once a second, so a seek finds them), and the
  force the arm puts on the surface, as measured (the tool's weight taken out), as an
  arrow at the tip (at ``rate_hz``);
- ``viz/log`` -- ``foxglove.Log``: every event, for Foxglove's Log panel;
- ``viz/wrench`` -- ``forcerig.WrenchViz`` (JSON): the measured wrench in the world frame,
  the force along the surface normal, the true one, and f_des, to plot side by side;
- ``viz/loop`` -- ``forcerig.LoopViz`` (JSON): how many steps old the applied command is.

The Foxglove messages are built and encoded by foxglove-sdk (protobuf, with the schemas it
ships): they are Foxglove's own definitions, so Foxglove reads them by construction, and
any protobuf reader can decode them from the schema in the file. The functions here are
pure (payload in, records out); the recorder does the writing.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import foxglove.layouts as fl
import foxglove.messages as fm
import msgspec
import numpy as np

from forcerig.bus.timing.clock import steps_per
from forcerig.bus.wire import schema
from forcerig.errors import ModelError
from forcerig.robot import GRAVITY

#: Rate of the 3D channels (transforms, arrow) and the wrench, Hz.
RATE_HZ: Final = 100.0
ARROW_M_PER_N: Final = 0.005  # m of arrow per N of measured force (10 N -> 5 cm)
SCENE_PERIOD_S: Final = 1.0  # the arm's and the surface's primitives are re-sent this often
SURFACE_SIZE: Final = (0.6, 0.6, 0.01)  # m: the surface drawn as a box, thin along the normal
TIP_OFFSET: Final = (0.0, 0.0, 0.12)  # m: the tip in the tool frame (the URDF's "tip")

TOPICS: Final = ("viz/tf", "viz/scene", "viz/log", "viz/wrench", "viz/loop")


@dataclass(frozen=True)
class Channel:
    """What a channel of this module is: its topic and its schema, as MCAP wants them."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


def _sdk_channel(topic: str, kind: Any) -> Channel:
    s = kind.get_schema()
    return Channel(topic, s.name, s.encoding, bytes(s.data), "protobuf")


def _json_channel(topic: str, kind: type[schema.Message]) -> Channel:
    return Channel(topic, kind.TYPE, "jsonschema", json.dumps(kind.json_schema()).encode(),
                   "json")


# -- the arm from its URDF ----------------------------------------------------------------
@dataclass(frozen=True)
class Joint:
    """A URDF joint: the child's frame is ``origin @ rot(axis, q)`` in the parent's."""

    name: str
    parent: str
    child: str
    origin: np.ndarray  # 4x4
    axis: tuple[float, float, float]
    revolute: bool


@dataclass(frozen=True)
class Visual:
    """A URDF visual: a primitive in its link's frame."""

    link: str
    origin: np.ndarray  # 4x4
    shape: str  # cylinder | box | sphere
    size: tuple[float, float, float]  # cylinder: (d, d, length); box: sides; sphere: (d, d, d)


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), \
        math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _origin(el: ET.Element | None) -> np.ndarray:
    T = np.eye(4)
    if el is not None:
        xyz = [float(v) for v in el.get("xyz", "0 0 0").split()]
        rpy = [float(v) for v in el.get("rpy", "0 0 0").split()]
        T[:3, :3] = _rpy(*rpy)
        T[:3, 3] = xyz
    return T


def parse_urdf(text: str, source: str = "URDF") -> tuple[list[Joint], list[Visual]]:
    """The joints (in file order: parents first, as the rig's URDF is written) and the
    visuals of a URDF. ModelError names the source and what is wrong."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ModelError(f"{source}: not XML: {exc}") from exc
    joints: list[Joint] = []
    for j in root.iter("joint"):
        kind = j.get("type", "")
        if kind not in ("revolute", "continuous", "fixed"):
            raise ModelError(f"{source}: joint {j.get('name')!r} of type {kind!r}; "
                             "allowed: revolute, continuous, fixed")
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            raise ModelError(f"{source}: joint {j.get('name')!r} without parent or child")
        ax = j.find("axis")
        a = np.array([float(v) for v in (ax.get("xyz", "0 0 1") if ax is not None
                                         else "0 0 1").split()])
        if a.shape != (3,) or not np.linalg.norm(a) > 0:
            raise ModelError(f"{source}: joint {j.get('name')!r} axis {a.tolist()}: allowed a "
                             "non-zero x y z")
        axis = tuple(float(v) for v in a / np.linalg.norm(a))
        joints.append(Joint(j.get("name", ""), parent.get("link", ""), child.get("link", ""),
                            _origin(j.find("origin")), axis,  # type: ignore[arg-type]
                            kind != "fixed"))
    visuals: list[Visual] = []
    for link in root.iter("link"):
        for v in link.iter("visual"):
            g = v.find("geometry")
            shape = g[0] if g is not None and len(g) else None
            if shape is None:
                continue
            if shape.tag == "cylinder":
                d, h = 2 * float(shape.get("radius", 0)), float(shape.get("length", 0))
                size = (d, d, h)
            elif shape.tag == "box":
                size = tuple(float(s) for s in shape.get("size", "0 0 0").split())  # type: ignore[assignment]
            elif shape.tag == "sphere":
                d = 2 * float(shape.get("radius", 0))
                size = (d, d, d)
            else:
                continue  # meshes: the rig's URDF has none
            visuals.append(Visual(link.get("name", ""), _origin(v.find("origin")), shape.tag,
                                  size))
    return joints, visuals


def _axis_rotation(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    """4x4 rotation by ``angle`` about the unit ``axis`` (Rodrigues), built in one go: numpy's
    small-array operations cost more than the arithmetic here."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    v = 1.0 - c
    return np.array([[c + x * x * v, x * y * v - z * s, x * z * v + y * s, 0.0],
                     [y * x * v + z * s, c + y * y * v, y * z * v - x * s, 0.0],
                     [z * x * v - y * s, z * y * v + x * s, c + z * z * v, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])


def joint_transforms(joints: list[Joint], q: list[float]) -> list[tuple[str, str, np.ndarray]]:
    """(parent, child, T_parent_child) of every joint at joint positions ``q`` (the
    revolute joints in file order: the URDF's joint angle is the DH q_j)."""
    out, i = [], 0
    for j in joints:
        T = j.origin
        if j.revolute:
            T = T @ _axis_rotation(j.axis, float(q[i]))
            i += 1
        out.append((j.parent, j.child, T))
    return out


def world_poses(transforms: list[tuple[str, str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Each frame's pose in the root frame (``world``), from (parent, child, T) in order."""
    poses: dict[str, np.ndarray] = {}
    for parent, child, T in transforms:
        poses.setdefault(parent, np.eye(4))
        poses[child] = poses[parent] @ T
    return poses


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method: stable for every angle)."""
    t = float(R[0, 0] + R[1, 1] + R[2, 2])
    if t > 0:
        s = 2.0 * math.sqrt(t + 1.0)
        return ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s,
                0.25 * s)
    i = int(np.argmax([R[0, 0], R[1, 1], R[2, 2]]))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 0.0))
    v = [0.0, 0.0, 0.0]
    v[i] = 0.25 * s
    v[j] = (R[j, i] + R[i, j]) / s
    v[k] = (R[k, i] + R[i, k]) / s
    return v[0], v[1], v[2], (R[k, j] - R[j, k]) / s


def _quaternion_x_to(d: tuple[float, float, float]) -> fm.Quaternion:
    """The rotation taking +x onto the unit vector ``d`` (an arrow points along +x):
    half way between them, q = (x cross d, 1 + x . d), normalised."""
    dx, dy, dz = d
    w = 1.0 + dx
    if w < 1e-9:  # d = -x: half a turn about z
        return fm.Quaternion(x=0.0, y=0.0, z=1.0, w=0.0)
    k = 1.0 / math.sqrt(w * w + dy * dy + dz * dz)
    return fm.Quaternion(x=0.0, y=-dz * k, z=dy * k, w=w * k)


def _rotation_z_to(n: np.ndarray) -> np.ndarray:
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ n)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(z, n)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


# -- Foxglove messages ----------------------------------------------------------------------
def _ts(ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _pose(T: np.ndarray) -> fm.Pose:
    x, y, z, w = quaternion(T[:3, :3])
    return fm.Pose(position=fm.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                   orientation=fm.Quaternion(x=x, y=y, z=z, w=w))


def _transform(ns: int, parent: str, child: str, T: np.ndarray) -> fm.FrameTransform:
    x, y, z, w = quaternion(T[:3, :3])
    return fm.FrameTransform(
        timestamp=_ts(ns), parent_frame_id=parent, child_frame_id=child,
        translation=fm.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        rotation=fm.Quaternion(x=x, y=y, z=z, w=w))


_GREY = fm.Color(r=0.75, g=0.75, b=0.78, a=1.0)
_ORANGE = fm.Color(r=0.95, g=0.55, b=0.1, a=1.0)
_TABLE = fm.Color(r=0.45, g=0.6, b=0.8, a=0.6)
_LEVELS: Final = {"info": fm.LogLevel.Info, "warn": fm.LogLevel.Warning,
                  "error": fm.LogLevel.Error}


class _Step(msgspec.Struct):
    step: int = -1


_STEP = msgspec.json.Decoder(_Step)  # the step alone: most per-step records are not drawn
_PER_STEP: Final = frozenset({schema.STATE, schema.TRUTH, schema.SAMPLE})
_STATE = msgspec.json.Decoder(schema.JointState)
_TRUTH = msgspec.json.Decoder(schema.PlantTruth)
_SAMPLE = msgspec.json.Decoder(schema.SensorSample)
_EVENT = msgspec.json.Decoder(schema.Event)


@dataclass
class Viz:
    """Turns the recorder's records into Foxglove's (see the module doc).

    ``feed(topic, payload, log_ns)`` is called with every record the recorder writes
    (topic without the prefix) and returns the records to write beside it, as
    (Channel, data, log_ns). Decimation is by the plant's step, so a lockstep and a
    realtime run of the same scenario hold the same frames.
    """

    joints: list[Joint]
    visuals: list[Visual]
    dt: float
    prefix: str = schema.PREFIX
    rate_hz: float = RATE_HZ
    surface_point: tuple[float, float, float] | None = None  # None: no surface
    surface_normal: tuple[float, float, float] = (-1.0, 0.0, 0.0)
    f_des: float = 0.0
    tool_mass: float = 0.0  # kg: its weight is taken out of the measured force
    channels: dict[str, Channel] = field(init=False)
    _every: int = field(init=False)
    _scene_every: int = field(init=False)
    _next_scene: int = field(init=False, default=0)
    _R_W_S: np.ndarray = field(init=False)
    _p_tip_W: np.ndarray = field(init=False)
    _truth: schema.PlantTruth | None = field(init=False, default=None)  # the newest
    _truths: dict[int, schema.PlantTruth] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ModelError(f"viz rate {self.rate_hz!r} Hz: allowed > 0")
        self._every = steps_per(self.rate_hz, self.dt)
        self._scene_every = max(1, round(SCENE_PERIOD_S / self.dt))
        self._R_W_S = np.eye(3)
        self._p_tip_W = np.zeros(3)
        # what does not move, worked out once (numpy's small operations are this view's cost)
        self._T_tip = np.eye(4)
        self._T_tip[:3, 3] = TIP_OFFSET
        self._fixed = [("tool", "ft_sensor", np.eye(4)), ("tool", "tip", self._T_tip)]
        n = np.asarray(self.surface_normal, dtype=float)
        self._n = n / np.linalg.norm(n)
        self._T_surface = np.eye(4)
        self._T_surface[:3, :3] = _rotation_z_to(self._n)
        if self.surface_point is not None:
            self._T_surface[:3, 3] = self.surface_point
        k = self.prefix + "/"
        self.channels = {
            "viz/tf": _sdk_channel(k + "viz/tf", fm.FrameTransforms),
            "viz/scene": _sdk_channel(k + "viz/scene", fm.SceneUpdate),
            "viz/log": _sdk_channel(k + "viz/log", fm.Log),
            schema.WRENCH_VIZ: _json_channel(k + schema.WRENCH_VIZ, schema.WRENCH_VIZ.type),
            schema.LOOP_VIZ: _json_channel(k + schema.LOOP_VIZ, schema.LOOP_VIZ.type),
        }

    @classmethod
    def for_scenario(cls, scen: Any, urdf: str, source: str = "URDF",
                     prefix: str = schema.PREFIX, rate_hz: float = RATE_HZ) -> Viz:
        """The view of a scenario's run: its arm (``urdf``, the text of the URDF the rig
        loads, read from ``source``), dt, surface (none when free), f_des."""
        joints, visuals = parse_urdf(urdf, source)
        env = scen.environment
        force_law = str(scen.controller.law).startswith("force")
        return cls(joints, visuals, scen.run.dt, prefix, rate_hz,
                   None if env.kind == "free" else tuple(env.point), tuple(env.normal),
                   float(scen.controller.f_des) if force_law else 0.0,
                   float(scen.plant.tool_mass))

    def feed(self, topic: str, payload: bytes, log_ns: int,
             step: int = -1) -> list[tuple[Channel, bytes, int]]:
        """The Foxglove records that go with one recorded record (most records: none).

        ``step``: the record's step if the caller has it (the recorder reads it anyway);
        the per-step records of the steps not drawn are then passed over undecoded -- the
        decode of every state and sample was most of this view's cost.
        """
        if topic in _PER_STEP:
            if step < 0:
                try:
                    step = _STEP.decode(payload).step
                except (msgspec.DecodeError, msgspec.ValidationError):
                    return []
            if step % self._every:
                return []
        try:
            if topic == schema.STATE:
                return self._on_state(_STATE.decode(payload), log_ns)
            if topic == schema.TRUTH:  # kept by step for the sample of that step
                tr = _TRUTH.decode(payload)
                self._truths[tr.step] = self._truth = tr
                if len(self._truths) > 256:  # a sample never comes: forget it
                    del self._truths[next(iter(self._truths))]
                return []
            if topic == schema.SAMPLE:
                return self._on_sample(_SAMPLE.decode(payload), log_ns)
            if topic.startswith(schema.EVENT + "/"):
                ev = _EVENT.decode(payload)
                msg = fm.Log(timestamp=_ts(log_ns), level=_LEVELS.get(ev.severity,
                                                                      fm.LogLevel.Unknown),
                             message=f"{ev.kind}: {ev.detail}" if ev.detail else ev.kind,
                             name=ev.node, file="", line=0)
                return [(self.channels["viz/log"], msg.encode(), log_ns)]
        except (msgspec.DecodeError, msgspec.ValidationError):
            return []  # the recorder already has it as it came; nothing to draw from
        return []

    def _on_state(self, st: schema.JointState, ns: int) -> list[tuple[Channel, bytes, int]]:
        tfs = joint_transforms(self.joints, st.q)
        poses = world_poses(tfs)
        tfs += self._fixed
        if self.surface_point is not None:
            T = self._T_surface.copy()
            x_e = self._truth.env_x if self._truth is not None else 0.0
            T[:3, 3] -= x_e * self._n  # the surface gives way along its normal
            tfs.append(("world", "surface", T))
        if "tool" in poses:
            self._R_W_S = poses["tool"][:3, :3]
            self._p_tip_W = (poses["tool"] @ self._T_tip)[:3, 3]
        loop = schema.LoopViz(step=st.step, hold=st.mode == "hold",
                              delay_steps=st.step - st.cmd_step if st.cmd_step >= 0 else -1)
        out = [(self.channels["viz/tf"], fm.FrameTransforms(
            transforms=[_transform(ns, p, c, T) for p, c, T in tfs]).encode(), ns),
            (self.channels[schema.LOOP_VIZ], loop.to_json(), ns)]
        if st.step >= self._next_scene:
            self._next_scene = st.step + self._scene_every
            out.append((self.channels["viz/scene"], self._scene(ns).encode(), ns))
        return out

    def _scene(self, ns: int) -> fm.SceneUpdate:
        by_link: dict[str, list[Visual]] = {}
        for v in self.visuals:
            by_link.setdefault(v.link, []).append(v)
        ents = []
        for link, vs in by_link.items():
            cyl = [fm.CylinderPrimitive(pose=_pose(v.origin), size=fm.Vector3(
                x=v.size[0], y=v.size[1], z=v.size[2]), bottom_scale=1.0, top_scale=1.0,
                color=_GREY) for v in vs if v.shape == "cylinder"]
            cubes = [fm.CubePrimitive(pose=_pose(v.origin), size=fm.Vector3(
                x=v.size[0], y=v.size[1], z=v.size[2]), color=_GREY)
                for v in vs if v.shape == "box"]
            spheres = [fm.SpherePrimitive(pose=_pose(v.origin), size=fm.Vector3(
                x=v.size[0], y=v.size[1], z=v.size[2]), color=_GREY)
                for v in vs if v.shape == "sphere"]
            ents.append(fm.SceneEntity(timestamp=_ts(ns), frame_id=link, id=f"arm/{link}",
                                       frame_locked=True, cylinders=cyl, cubes=cubes,
                                       spheres=spheres))
        if self.surface_point is not None:
            sx, sy, sz = SURFACE_SIZE
            T = np.eye(4)
            T[2, 3] = -sz / 2  # the box's top face is the surface
            ents.append(fm.SceneEntity(
                timestamp=_ts(ns), frame_id="surface", id="surface", frame_locked=True,
                cubes=[fm.CubePrimitive(pose=_pose(T), size=fm.Vector3(x=sx, y=sy, z=sz),
                                        color=_TABLE)]))
        return fm.SceneUpdate(entities=ents)

    def _on_sample(self, s: schema.SensorSample, ns: int) -> list[tuple[Channel, bytes, int]]:
        w = np.asarray(s.wrench_S, dtype=float)
        t_W, f_W = self._R_W_S @ w[:3], self._R_W_S @ w[3:]
        # the tool pushes on the flange with the surface's push and its own weight:
        # what the surface gets from the arm is the rest, reversed
        f_on_surface = -(f_W - np.array([0.0, 0.0, -GRAVITY * self.tool_mass]))
        n = self._n
        truth = self._truths.pop(s.step, None) or self._truth  # a later one, if it is late
        true_n = float(np.asarray(truth.f_contact_W) @ n) if truth is not None else 0.0
        wv = schema.WrenchViz(step=s.step, fx=float(f_W[0]), fy=float(f_W[1]),
                              fz=float(f_W[2]), tx=float(t_W[0]), ty=float(t_W[1]),
                              tz=float(t_W[2]), f_n=float(-f_on_surface @ n),
                              f_n_true=true_n, f_des=self.f_des)
        out = [(self.channels[schema.WRENCH_VIZ], wv.to_json(), ns)]
        fx, fy, fz = (float(v) for v in f_on_surface)
        mag = math.sqrt(fx * fx + fy * fy + fz * fz)
        arrows = []
        if mag > 1e-6:
            px, py, pz = (float(v) for v in self._p_tip_W)
            length = mag * ARROW_M_PER_N
            arrows.append(fm.ArrowPrimitive(
                pose=fm.Pose(position=fm.Vector3(x=px, y=py, z=pz),
                             orientation=_quaternion_x_to((fx / mag, fy / mag, fz / mag))),
                shaft_length=0.8 * length, shaft_diameter=0.01, head_length=0.2 * length,
                head_diameter=0.025, color=_ORANGE))
        ent = fm.SceneEntity(timestamp=_ts(ns), frame_id="world", id="wrench",
                             frame_locked=False, arrows=arrows)
        out.append((self.channels["viz/scene"], fm.SceneUpdate(entities=[ent]).encode(), ns))
        return out


def layout(prefix: str = schema.PREFIX) -> fl.Layout:
    """A Foxglove layout that opens a log ready to read: the arm in 3D, force vs f_des,
    the loop delay, the CAN frames and the events (``docs/foxglove-layout.json``)."""
    def path(topic: str, fld: str) -> str:  # a topic without a leading / is quoted
        return f'"{topic}".{fld}'

    k = prefix
    three = fl.ThreeDeePanel(title="arm", config=fl.ThreeDeeConfig(
        follow_tf="world", topics={f"{k}/viz/scene": fl.BaseRendererSceneUpdateTopicSettings(
            visible=True)},
        camera_state=fl.ThreeDeeCameraState(distance=2.5, phi=60.0, theta_offset=45.0,
                                            target=(0.35, -0.1, 0.5), perspective=True)))
    force = fl.PlotPanel(title="force along the surface normal vs f_des, N",
                         config=fl.PlotConfig(paths=[
                             fl.PlotSeries(value=path(f"{k}/viz/wrench", "f_n"),
                                           label="measured"),
                             fl.PlotSeries(value=path(f"{k}/viz/wrench", "f_n_true"),
                                           label="true"),
                             fl.PlotSeries(value=path(f"{k}/viz/wrench", "f_des"),
                                           label="f_des", line_style="dashed")],
                             show_legend=True))
    delay = fl.PlotPanel(title="loop delay: the applied command's state, steps behind",
                         config=fl.PlotConfig(paths=[fl.PlotSeries(
                             value=path(f"{k}/viz/loop", "delay_steps"), label="delay",
                             line_interpolation="step")], show_legend=True))
    can_panel = fl.RawMessagesPanel(title="CAN frames (loopback bus)",
                                    config=fl.RawMessagesConfig(topic_path='"can/loopback"'))
    log_panel = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=f"{k}/viz/log"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=force), fl.SplitItem(content=delay),
        fl.SplitItem(content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=can_panel), fl.SplitItem(content=log_panel)]))])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1.2, content=three), fl.SplitItem(content=right)]))


LAYOUT_PATH: Final = Path("docs/foxglove-layout.json")


def picture(log_path: Path, out: Path, at: float | None = None) -> tuple[Path, int]:
    """Draw the arm pressing its surface from a log: its URDF attachment and a plant state
    (at ``at`` s of simulated time, or the one with the largest contact force), through
    the same transforms as ``viz/tf``; the measured force as an arrow. Returns the PNG and
    the step drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mcap.reader import make_reader

    from forcerig.rig.metrics.analysis import read_log

    with log_path.open("rb") as f:
        urdf = next((a.data.decode() for a in make_reader(f).iter_attachments()
                     if a.name.endswith(".urdf")), None)
    if urdf is None:
        raise ModelError(f"{log_path}: no URDF attached (a log of an older rig?)")
    joints, _ = parse_urdf(urdf, f"{log_path}: its URDF")
    log = read_log(log_path)
    states = {m["step"]: m for m in log.get(schema.STATE)}
    truths = {m["step"]: m for m in log.get(schema.TRUTH)}
    samples = {m["step"]: m for m in log.get(schema.SAMPLE)}
    if not states:
        raise ModelError(f"{log_path}: no plant states to draw")
    if at is not None:
        step = min(states, key=lambda k: abs(states[k]["t"] - at))
    else:
        step = max(states, key=lambda k: abs(truths.get(k, {}).get("f_contact_W", [0, 0, 0])[2])
                   if k in truths else 0.0)
    poses = world_poses(joint_transforms(joints, states[step]["q"]))
    T_tip = poses["tool"].copy()
    T_tip[:3, 3] = (poses["tool"] @ [*TIP_OFFSET, 1.0])[:3]
    chain = ["base", *(f"link{i}" for i in range(1, 7)), "tool"]
    pts = np.array([poses[n][:3, 3] for n in chain] + [T_tip[:3, 3]])
    fig = plt.figure(figsize=(6.4, 5.2))
    ax = fig.add_subplot(projection="3d")
    ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color="0.35", lw=6, ms=7,
            solid_capstyle="round", label="PUMA 560 (link frames)")
    ax.plot([0, 0], [0, 0], [0, pts[0, 2] + 0.67], color="0.55", lw=10)  # the column
    env = json.loads(log.metadata.get("forcerig", {}).get("scenario", "{}")).get(
        "environment", {})
    if env.get("kind", "free") != "free":
        n = np.asarray(env["normal"], dtype=float)
        R = _rotation_z_to(n / np.linalg.norm(n))
        c = np.asarray(env["point"], dtype=float)
        u, v = R[:, 0] * 0.3, R[:, 1] * 0.3
        corners = np.array([c + u + v, c - u + v, c - u - v, c + u - v, c + u + v])
        ax.plot_trisurf(corners[:4, 0], corners[:4, 1], corners[:4, 2], color="tab:blue",
                        alpha=0.35)
    s = samples.get(step)
    if s is not None:
        f_W = poses["tool"][:3, :3] @ np.asarray(s["wrench_S"][3:], dtype=float)
        mass = float(json.loads(log.metadata.get("forcerig", {}).get("scenario", "{}"))
                     .get("plant", {}).get("tool_mass", 0.0))
        d = -(f_W - np.array([0.0, 0.0, -GRAVITY * mass])) * 0.01  # 1 cm per N
        p = T_tip[:3, 3]
        ax.quiver(p[0], p[1], p[2], d[0], d[1], d[2], color="tab:orange", lw=2.5,
                  label=f"force on the surface, measured: {np.linalg.norm(d) * 100:.1f} N")
    ax.set_xlim(-0.2, 0.8)
    ax.set_ylim(-0.5, 0.5)
    ax.set_zlim(0.0, 1.0)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x, m")
    ax.set_ylabel("y, m")
    ax.set_zlabel("z, m")
    ax.view_init(elev=18, azim=-60)
    ax.set_title(f"{log_path.name}: t = {states[step]['t']:.3f} s", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out, step


def main(argv: list[str] | None = None) -> int:
    """Foxglove's layout for the rig's logs, and a picture of the arm from a log."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m forcerig.rig.recording.viz",
                                 description=main.__doc__)
    sub = ap.add_subparsers(dest="what", required=True)
    lay = sub.add_parser("layout", help="write the Foxglove layout "
                         "(Foxglove: Layouts -> Import from file)")
    lay.add_argument("--prefix", default=schema.PREFIX, help="the rig's topic prefix")
    lay.add_argument("-o", "--out", type=Path, default=LAYOUT_PATH,
                     help=f"where to write it (default {LAYOUT_PATH})")
    pic = sub.add_parser("picture", help="draw the arm pressing its surface from a log")
    pic.add_argument("log", type=Path, help="the run's .mcap")
    pic.add_argument("-o", "--out", type=Path, required=True, help="the PNG to write")
    pic.add_argument("--at", type=float, help="simulated time to draw, s (default: the "
                     "largest contact force)")
    args = ap.parse_args(argv)
    if args.what == "layout":
        text = json.dumps(json.loads(layout(args.prefix).to_json()), indent=2) + "\n"
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        print(f"wrote {args.out}")
    else:
        out, step = picture(args.log, args.out, args.at)
        print(f"wrote {out} (step {step})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
