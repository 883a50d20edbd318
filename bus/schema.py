"""Every message of the rig, defined once.

The wire format is JSON (UTF-8, one object per Zenoh sample), so that any program can
decode it without this package, and the recorder stores the payload verbatim in MCAP
with the JSON Schema generated here (``message_encoding = "json"``,
``schema encoding = "jsonschema"``), which Foxglove and the standard MCAP readers
decode and plot.

Conventions (see README "Wire protocol"):
- ``step`` is the plant's step index, ``t`` its simulation time in s.
- ``seq`` counts the messages of one sender on one key from 0; a gap is a lost message.
- ``send_ns`` / ``*_recv_ns`` are ``time.monotonic_ns()`` of the sending / receiving
  process (CLOCK_MONOTONIC is shared by all processes of a host), so the log gives
  per-hop latency.
- Spatial vectors are [angular; linear]: a wrench is [torque (N m); force (N)].
- Names carry frames: ``_W`` world, ``_S`` sensor frame.
"""

from __future__ import annotations

import json
import types
import typing
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Self

from bus.errors import ProtocolError

PREFIX = "forcerig"


def key(name: str, prefix: str = PREFIX) -> str:
    """The Zenoh key expression of a topic, e.g. ``key("plant/state")``."""
    return f"{prefix}/{name}"


@dataclass(frozen=True, slots=True)
class Message:
    """Base of all wire messages: JSON encode/decode and JSON Schema."""

    TYPE: ClassVar[str] = "forcerig.Message"
    DOC: ClassVar[str] = ""

    def to_json(self) -> bytes:
        """Encode as compact UTF-8 JSON (floats round-trip exactly)."""
        return json.dumps(
            {f.name: getattr(self, f.name) for f in fields(self)}, separators=(",", ":")
        ).encode()

    @classmethod
    def from_json(cls, payload: bytes | str) -> Self:
        """Decode a payload, raising ProtocolError on malformed or incomplete input."""
        try:
            obj = json.loads(payload)
        except (ValueError, UnicodeDecodeError) as exc:
            raise ProtocolError(f"{cls.TYPE}: not JSON: {exc}") from exc
        if not isinstance(obj, dict):
            raise ProtocolError(f"{cls.TYPE}: expected an object, got {type(obj).__name__}")
        try:
            return cls(**obj)
        except TypeError as exc:
            raise ProtocolError(f"{cls.TYPE}: {exc}") from exc

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """JSON Schema (draft 2020-12) of this message type."""
        hints = typing.get_type_hints(cls)
        props = {}
        for f in fields(cls):
            props[f.name] = _schema_of(hints[f.name])
            desc = (f.metadata or {}).get("doc")
            if desc:
                props[f.name]["description"] = desc
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": cls.TYPE,
            "description": cls.DOC or (cls.__doc__ or "").strip().split("\n")[0],
            "type": "object",
            "properties": props,
            "required": [f.name for f in fields(cls)],
        }


def _schema_of(tp: Any) -> dict[str, Any]:
    origin = typing.get_origin(tp)
    if tp is float:
        return {"type": "number"}
    if tp is int:
        return {"type": "integer"}
    if tp is str:
        return {"type": "string"}
    if tp is bool:
        return {"type": "boolean"}
    if origin in (list, tuple):
        (item,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        return {"type": "array", "items": _schema_of(item)}
    if origin is dict:
        _, val = typing.get_args(tp)
        return {"type": "object", "additionalProperties": _schema_of(val)}
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_schema_of(a) for a in typing.get_args(tp)]}
    raise TypeError(f"no JSON schema for {tp!r}")


def doc(text: str) -> Any:
    """Field metadata carrying the field's description into the JSON Schema."""
    return field(metadata={"doc": text})


@dataclass(frozen=True, slots=True)
class JointState(Message):
    """Plant -> controller, every plant step: what the joint encoders read."""

    TYPE: ClassVar[str] = "forcerig.JointState"
    step: int = doc("plant step index k; the state is after k steps")
    t: float = doc("simulation time k*dt, s")
    seq: int = doc("per-sender sequence number")
    send_ns: int = doc("sender monotonic time, ns")
    q: list[float] = doc("joint positions, rad (DH convention)")
    dq: list[float] = doc("joint velocities, rad/s")
    tau: list[float] = doc("torque applied during the step that led here, N m")
    cmd_step: int = doc("step of the state the applied command answered; -1 = hold torque")
    cmd_seq: int = doc("seq of the applied command; -1 if none")
    cmd_recv_ns: int = doc("plant monotonic time the applied command arrived; 0 if none")
    mode: str = doc("'run' (commands applied) or 'hold' (watchdog: gravity + damping)")


@dataclass(frozen=True, slots=True)
class PlantTruth(Message):
    """Plant -> sensor (and log), every plant step: the true wrench and contact state."""

    TYPE: ClassVar[str] = "forcerig.PlantTruth"
    step: int = doc("plant step index")
    t: float = doc("simulation time, s")
    seq: int = doc("per-sender sequence number")
    send_ns: int = doc("sender monotonic time, ns")
    wrench_S: list[float] = doc(
        "true wrench of the tool on the flange at the F/T sensor, sensor frame, [N m; N]"
    )
    tip_W: list[float] = doc("true tool-tip position, world frame, m")
    f_contact_W: list[float] = doc("force of the environment on the tool tip, world, N")
    f_dist_W: list[float] = doc("external disturbance force applied this step, world, N")
    p_dist_W: list[float] = doc("true position of the point the disturbance acts on, world, m")
    in_contact: bool = doc("tool tip touches the environment this step")
    env_x: float = doc("surface displacement along its normal (spring-damper surface), m")


@dataclass(frozen=True, slots=True)
class Command(Message):
    """Controller -> plant: the joint torque answering one state."""

    TYPE: ClassVar[str] = "forcerig.Command"
    step: int = doc("step of the JointState this command answers")
    seq: int = doc("per-sender sequence number")
    send_ns: int = doc("sender monotonic time, ns")
    tau: list[float] = doc("commanded joint torque, N m")
    state_seq: int = doc("seq of the JointState used")
    state_recv_ns: int = doc("controller monotonic time that state arrived, ns")
    ft_sample: int = doc("sensor sample index used (unwrapped counter); -1 if none")
    ft_recv_ns: int = doc("controller monotonic time that F/T sample's last frame arrived")
    ft_stale: bool = doc("the F/T reading used is older than expected")
    err: list[float] = doc("the law's error vector (joint or task space), for plots")
    status: str = doc("'ok' or why a safe command was sent instead")
    tick: int = doc("controller tick: the newest plant step it had received when it computed "
                    "this; = step unless the state link delays or loses states (lockstep: "
                    "the plant waits for tick k - command_delay)")


@dataclass(frozen=True, slots=True)
class SensorSample(Message):
    """Sensor -> log, per sample: what was put on the CAN bus and when."""

    TYPE: ClassVar[str] = "forcerig.SensorSample"
    step: int = doc("plant step at which the sensor sampled (the truth it measured: truth_seq)")
    seq: int = doc("per-sender sequence number")
    send_ns: int = doc("monotonic time just before the sample's first CAN frame was sent, ns")
    sample: int = doc("unwrapped sample index (the CAN counter is this mod 256)")
    truth_seq: int = doc("seq of the PlantTruth sampled")
    truth_recv_ns: int = doc("sensor monotonic time the PlantTruth arrived, ns")
    counts: list[int] = doc("[Tx, Ty, Tz, Fx, Fy, Fz] in counts as sent")
    status: int = doc("status byte as sent (bit 0 saturation, bit 1 fault, bit 2 tared)")
    wrench_S: list[float] = doc("the measured wrench as encoded, [N m; N]")


@dataclass(frozen=True, slots=True)
class Event(Message):
    """Any node -> orchestrator and log: something worth knowing happened."""

    TYPE: ClassVar[str] = "forcerig.Event"
    node: str = doc("plant | sensor | controller | rig")
    kind: str = doc("e.g. ready, watchdog_trip, torque_refused, can_malformed, stale, error")
    step: int = doc("plant step when it happened; -1 if unknown")
    send_ns: int = doc("sender monotonic time, ns")
    severity: str = doc("info | warn | error")
    detail: str = doc("human-readable detail")


@dataclass(frozen=True, slots=True)
class Stats(Message):
    """Any node -> log, at the end of a run: its counters."""

    TYPE: ClassVar[str] = "forcerig.Stats"
    node: str = doc("plant | sensor | controller")
    send_ns: int = doc("sender monotonic time, ns")
    counters: dict[str, int] = doc("named counters, e.g. late_commands, can_malformed")
    values: dict[str, float] = doc("named figures, e.g. loop period p99")


@dataclass(frozen=True, slots=True)
class RunControl(Message):
    """Orchestrator -> nodes: start or stop the run."""

    TYPE: ClassVar[str] = "forcerig.RunControl"
    cmd: str = doc("start | stop")
    send_ns: int = doc("sender monotonic time, ns")


@dataclass(frozen=True, slots=True)
class CanFrame(Message):
    """A CAN frame as recorded from the bus (the bus itself carries raw CAN)."""

    TYPE: ClassVar[str] = "forcerig.CanFrame"
    recv_ns: int = doc("recorder monotonic time the frame was seen, ns")
    arbitration_id: int = doc("CAN identifier")
    is_extended_id: bool = doc("29-bit identifier")
    dlc: int = doc("data length")
    data: list[int] = doc("payload bytes")
    channel: str = doc("bus the frame was seen on, e.g. socketcan:vcan0")


#: Topic name (under PREFIX) -> message type. Events are "event/<node>".
TOPICS: dict[str, type[Message]] = {
    "plant/state": JointState,
    "plant/truth": PlantTruth,
    "controller/command": Command,
    "sensor/sample": SensorSample,
    "event": Event,
    "stats": Stats,
    "control": RunControl,
}

ALIVE = "alive"  # liveliness tokens: <prefix>/alive/<node>


def type_for_key(key_expr: str, prefix: str = PREFIX) -> type[Message]:
    """The message type of a key expression (``forcerig/event/plant`` -> Event)."""
    rest = key_expr[len(prefix) + 1 :] if key_expr.startswith(prefix + "/") else key_expr
    if rest in TOPICS:
        return TOPICS[rest]
    head = rest.split("/", 1)[0]
    if head in TOPICS:
        return TOPICS[head]
    raise ProtocolError(f"unknown topic {key_expr!r}; known: {sorted(TOPICS)}")
