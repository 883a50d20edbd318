"""Every message of the rig, defined once.

The wire format is JSON (UTF-8, one object per Zenoh sample), so that any program can
decode it without this package, and the recorder stores the payload verbatim in MCAP
with the JSON Schema generated here (``message_encoding = "json"``,
``schema encoding = "jsonschema"``), which Foxglove and the standard MCAP readers
decode and plot.

Conventions (see docs/wire.md):
- ``step`` is the plant's step index, ``t`` its simulation time in s.
- ``seq`` counts the messages of one sender on one key from 0; a gap is a lost message.
- ``send_ns`` / ``*_recv_ns`` are ``time.monotonic_ns()`` of the sending / receiving
  process (CLOCK_MONOTONIC is shared by all processes of a host), so the log gives
  per-hop latency.
- Spatial vectors are [angular; linear]: a wrench is [torque (N m); force (N)].
- Names carry frames: ``_W`` world, ``_S`` sensor frame.
"""

from __future__ import annotations

import functools
import json
import re
import struct
from typing import Annotated, Any, ClassVar, Generic, Self, TypeVar

import msgspec

from forcerig.errors import ConfigError, ProtocolError

PREFIX = "forcerig"  # the default; a rig's own is ``--prefix`` (rigs that share a router)
#: What a prefix may not hold: it is one chunk of a Zenoh key expression, so no chunk
#: separator, no wildcard (``*``, ``$*``), none of Zenoh's reserved ``?`` and ``#``, and no
#: whitespace (a key a shell or a log line would split).
_PREFIX_BAD = re.compile(r"[/*$?#\s]")


def check_prefix(name: str, flag: str = "option.prefix") -> str:
    """``name`` if it is one Zenoh key chunk that can head a rig's keys, else ConfigError.

    Two rigs on one router cross unless their prefixes differ; a prefix with a ``/`` or a
    wildcard would make one rig's keys match another's, so it is refused, naming ``flag``.
    """
    bad = _PREFIX_BAD.search(name)
    if not name or bad or name.startswith("@"):
        why = ("it is empty" if not name else
               f"it holds {bad.group()!r}" if bad else "a leading '@' is Zenoh's (verbatim chunks)")
        raise ConfigError(f"{flag} {name!r}: not a Zenoh key chunk ({why}); allowed: letters, "
                          "digits and punctuation but / * $ ? # and no spaces, e.g. rig-a")
    return name


def key(name: str, prefix: str = PREFIX) -> str:
    """The Zenoh key expression of a topic, e.g. ``key(STATE)`` is ``forcerig/plant/state``."""
    return f"{prefix}/{name}"


class Message(msgspec.Struct, frozen=True):
    """Base of all wire messages: JSON encode/decode and JSON Schema.

    msgspec Structs: the encoder writes the same compact JSON as ``json.dumps`` in ~1-2 us
    (``json`` took ~15 us for a JointState, a third of the plant's step), and the decoder
    is typed: a field of the wrong type (``"q": "abc"``) is a ProtocolError at the
    receiver, counted and dropped, not a crash in the loop. A non-finite float is written
    as ``null``, which no receiver accepts as a number.
    """

    TYPE: ClassVar[str] = "forcerig.Message"
    DOC: ClassVar[str] = ""

    def to_json(self) -> bytes:
        """Encode as compact UTF-8 JSON (floats round-trip exactly)."""
        return _ENCODER.encode(self)

    @classmethod
    def from_json(cls, payload: bytes | bytearray | memoryview | str) -> Self:
        """Decode a payload, raising ProtocolError on malformed or incomplete input."""
        dec = _DECODERS.get(cls)
        if dec is None:
            dec = _DECODERS[cls] = msgspec.json.Decoder(cls)
        try:
            return dec.decode(payload)  # type: ignore[no-any-return]
        except (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError) as exc:
            raise ProtocolError(f"{cls.TYPE}: {exc}") from exc

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """JSON Schema (draft 2020-12) of this message type, flat (no ``$ref``)."""
        (_ref,), comps = msgspec.json.schema_components([cls])
        body = dict(comps[cls.__name__])
        body.pop("title", None)
        return _with_properties({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": cls.TYPE,
            "description": cls.DOC or (cls.__doc__ or "").strip().split("\n")[0],
            **{k: v for k, v in body.items() if k != "description"},
        })


def _with_properties(node: Any) -> Any:
    """``node`` with ``"properties": {}`` on every object schema that has none (a dict
    field: ``additionalProperties`` only). Foxglove's JSON Schema parser refuses an object
    without ``properties``, and with it refused the whole channel (``forcerig.Stats``)."""
    if isinstance(node, dict):
        out = {k: _with_properties(v) for k, v in node.items()}
        if out.get("type") == "object" and "properties" not in out:
            out["properties"] = {}
        return out
    if isinstance(node, list):
        return [_with_properties(v) for v in node]
    return node


_ENCODER = msgspec.json.Encoder()
_DECODERS: dict[type[Message], msgspec.json.Decoder[Any]] = {}


class _Stamp(msgspec.Struct):
    send_ns: int = 0
    seq: int = -1
    step: int = -1


_STAMP = msgspec.json.Decoder(_Stamp)


def send_ns_of(payload: bytes) -> int:
    """The ``send_ns`` of any message's payload without decoding the rest; 0 if none."""
    return stamp_of(payload)[0]


def stamp_of(payload: bytes) -> tuple[int, int, int]:
    """The ``send_ns``, ``seq`` and ``step`` of any message's payload in one partial decode
    (~1 us).

    (0, -1, -1) where a field is missing or the payload is not a JSON object: the recorder
    stamps each record (by its sender's time, or by its step in lockstep) and follows each
    sender's sequence this way.
    """
    try:
        st = _STAMP.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return 0, -1, -1
    return st.send_ns, st.seq, st.step


def doc(text: str) -> msgspec.Meta:
    """A field's description, carried into the JSON Schema: ``x: Annotated[T, doc("...")]``."""
    return msgspec.Meta(description=text)


class JointState(Message, frozen=True):
    """Plant -> controller, every plant step: what the joint encoders read."""

    TYPE: ClassVar[str] = "forcerig.JointState"
    step: Annotated[int, doc("plant step index k; the state is after k steps")]
    t: Annotated[float, doc("simulation time k*dt, s")]
    seq: Annotated[int, doc("per-sender sequence number")]
    send_ns: Annotated[int, doc("sender monotonic time, ns")]
    q: Annotated[list[float], doc("joint positions, rad: n, the arm's joints in its URDF "
                                   "chain's order (the PUMA's: its DH angles)")]
    dq: Annotated[list[float], doc("joint velocities, rad/s, n (as q)")]
    tau: Annotated[list[float], doc("torque applied during the step that led here, N m, n (as q)")]
    cmd_step: Annotated[int, doc(
        "step of the state the applied command answered; -1 = hold torque")]
    cmd_seq: Annotated[int, doc("seq of the applied command; -1 if none")]
    cmd_recv_ns: Annotated[int, doc(
        "plant monotonic time the applied command arrived in the plant's process (after the "
        "link's injected delay, if any), ns; 0 if none")]
    mode: Annotated[str, doc("'run' (commands applied) or 'hold' (watchdog: gravity + damping)")]
    cmd_used_ns: Annotated[int, doc(
        "plant monotonic time its loop first applied that command, ns; "
        "cmd_used_ns - cmd_recv_ns is the time it waited for the step; 0 if none")] = 0


class PlantTruth(Message, frozen=True):
    """Plant -> sensor (and log), every plant step: the true wrench and contact state."""

    TYPE: ClassVar[str] = "forcerig.PlantTruth"
    step: Annotated[int, doc("plant step index")]
    t: Annotated[float, doc("simulation time, s")]
    seq: Annotated[int, doc("per-sender sequence number")]
    send_ns: Annotated[int, doc("sender monotonic time, ns")]
    wrench_S: Annotated[list[float], doc(
        "true wrench of the tool on the flange at the F/T sensor, sensor frame, [N m; N]"
    )]
    tip_W: Annotated[list[float], doc("true tool-tip position, world frame, m")]
    f_contact_W: Annotated[list[float], doc("force of the environment on the tool tip, world, N")]
    f_dist_W: Annotated[list[float], doc("external disturbance force applied this step, world, N")]
    p_dist_W: Annotated[list[float], doc(
        "true position of the point the disturbance acts on, world, m")]
    in_contact: Annotated[bool, doc("tool tip touches the environment this step")]
    env_x: Annotated[float, doc("surface displacement along its normal (spring-damper surface), m")]


class Command(Message, frozen=True):
    """Controller -> plant: the joint torque answering one state."""

    TYPE: ClassVar[str] = "forcerig.Command"
    step: Annotated[int, doc("step of the JointState this command answers")]
    seq: Annotated[int, doc("per-sender sequence number")]
    send_ns: Annotated[int, doc("sender monotonic time, ns")]
    tau: Annotated[list[float], doc("commanded joint torque, N m: n, one per joint "
                                     "of the arm (as JointState.q)")]
    state_seq: Annotated[int, doc("seq of the JointState used")]
    state_recv_ns: Annotated[int, doc(
        "controller monotonic time that state arrived in its process (after the link's "
        "injected delay, if any), ns")]
    ft_sample: Annotated[int, doc("sensor sample index used (unwrapped counter); -1 if none")]
    ft_recv_ns: Annotated[int, doc(
        "controller monotonic time that F/T sample's last frame arrived (the kernel's stamp "
        "of its socket, where the bus gives one), ns")]
    ft_stale: Annotated[bool, doc("the F/T reading used is older than expected")]
    err: Annotated[list[float], doc("the law's error vector (joint or task space), for plots")]
    status: Annotated[str, doc("'ok' or why a safe command was sent instead")]
    tick: Annotated[int, doc(
        "controller tick: the newest plant step it had received when it computed this; = step "
        "unless the state link delays or loses states (lockstep: the plant waits for tick "
        "k - command_delay)")]
    state_used_ns: Annotated[int, doc(
        "controller monotonic time its loop took that state to answer it, ns (also when it "
        "used the F/T sample); 0 if not said")] = 0


class SensorSample(Message, frozen=True):
    """Sensor -> log, per sample: what was put on the CAN bus and when."""

    TYPE: ClassVar[str] = "forcerig.SensorSample"
    step: Annotated[int, doc(
        "plant step at which the sensor sampled (the truth it measured: truth_seq)")]
    seq: Annotated[int, doc("per-sender sequence number")]
    send_ns: Annotated[int, doc(
        "monotonic time just before the sample's first CAN frame was sent, ns")]
    sample: Annotated[int, doc("unwrapped sample index (the CAN counter is this mod 256)")]
    truth_seq: Annotated[int, doc("seq of the PlantTruth sampled")]
    truth_recv_ns: Annotated[int, doc(
        "sensor monotonic time the PlantTruth arrived in its process, ns")]
    counts: Annotated[list[int], doc("[Tx, Ty, Tz, Fx, Fy, Fz] in counts as sent")]
    status: Annotated[int, doc("status byte as sent (bit 0 saturation, bit 1 fault, bit 2 tared)")]
    wrench_S: Annotated[list[float], doc("the measured wrench as encoded, [N m; N]")]
    truth_used_ns: Annotated[int, doc(
        "sensor monotonic time its loop took that PlantTruth, ns; 0 if not said")] = 0


class Event(Message, frozen=True):
    """Any node -> orchestrator and log: something worth knowing happened."""

    TYPE: ClassVar[str] = "forcerig.Event"
    node: Annotated[str, doc("plant | sensor | controller | rig")]
    kind: Annotated[str, doc(
        "e.g. ready, watchdog_trip, torque_refused, can_malformed, stale, error")]
    step: Annotated[int, doc("plant step when it happened; -1 if unknown")]
    send_ns: Annotated[int, doc("sender monotonic time, ns")]
    severity: Annotated[str, doc("info | warn | error")]
    detail: Annotated[str, doc("human-readable detail")]


class Stats(Message, frozen=True):
    """Any node -> log, at the end of a run: its counters."""

    TYPE: ClassVar[str] = "forcerig.Stats"
    node: Annotated[str, doc("plant | sensor | controller")]
    send_ns: Annotated[int, doc("sender monotonic time, ns")]
    counters: Annotated[dict[str, int], doc("named counters, e.g. late_commands, can_malformed")]
    values: Annotated[dict[str, float], doc("named figures, e.g. loop period p99")]


class RunControl(Message, frozen=True):
    """Orchestrator -> nodes: start or stop the run."""

    TYPE: ClassVar[str] = "forcerig.RunControl"
    cmd: Annotated[str, doc("start | stop")]
    send_ns: Annotated[int, doc("sender monotonic time, ns")]


class CanFrame(Message, frozen=True):
    """A CAN frame as recorded from the bus (the bus itself carries raw CAN)."""

    TYPE: ClassVar[str] = "forcerig.CanFrame"
    recv_ns: Annotated[int, doc("recorder monotonic time the frame was seen, ns")]
    arbitration_id: Annotated[int, doc("CAN identifier")]
    is_extended_id: Annotated[bool, doc("29-bit identifier")]
    dlc: Annotated[int, doc("data length")]
    data: Annotated[list[int], doc("payload bytes")]
    channel: Annotated[str, doc("bus the frame was seen on, e.g. socketcan:vcan0")]
    send_ns: Annotated[int, doc(
        "the bus's timestamp of the frame, on the recorder's monotonic clock, ns: the "
        "sender's (loopback hub) or the kernel's (SocketCAN); 0 if unknown")] = 0


class WrenchViz(Message, frozen=True):
    """Log only (Foxglove's plots): the measured wrench in the world frame, and the force
    along the surface's normal beside the true one and f_des."""

    TYPE: ClassVar[str] = "forcerig.WrenchViz"
    step: Annotated[int, doc("plant step the sensor sampled at")]
    fx: Annotated[float, doc("measured force of the tool on the flange, world, N")]
    fy: Annotated[float, doc("measured force, world, N")]
    fz: Annotated[float, doc("measured force, world, N")]
    tx: Annotated[float, doc("measured torque, world, N m")]
    ty: Annotated[float, doc("measured torque, world, N m")]
    tz: Annotated[float, doc("measured torque, world, N m")]
    f_n: Annotated[float, doc(
        "measured force of the arm on the surface along its normal (pressing > 0), the "
        "tool's weight taken out, N")]
    f_n_true: Annotated[float, doc("true contact force along the normal (pressing > 0), N")]
    f_des: Annotated[float, doc("the force law's target, N (0 for the other laws)")]


class LoopViz(Message, frozen=True):
    """Log only (Foxglove's plots): how late the command the plant applied was."""

    TYPE: ClassVar[str] = "forcerig.LoopViz"
    step: Annotated[int, doc("plant step")]
    delay_steps: Annotated[int, doc(
        "step - cmd_step: how many steps old the state the applied command answered is; "
        "-1: no command")]
    hold: Annotated[bool, doc("the watchdog holds the arm")]


M = TypeVar("M", bound=Message)


class Topic(str, Generic[M]):
    """A topic's name (under the prefix) with the type of the messages it carries.

    A ``str``, so it is the name wherever a name is used (a log's channel, a dict's key, a
    counter): ``STATE == "plant/state"`` (but for msgspec, which encodes :attr:`name`).
    What it adds is ``.type``, so that a node's inbox and a log's reader take the message
    type from the topic, said once here, rather than pairing a name and a type again at
    each use.
    """

    type: type[M]

    def __new__(cls, name: str, kind: type[M]) -> Topic[M]:
        """The topic ``name`` of messages of ``kind``."""
        out = super().__new__(cls, name)
        out.type = kind
        return out

    @property
    def name(self) -> str:
        """The name as a plain ``str`` (what msgspec encodes: it refuses a str's subclass)."""
        return str(self)

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled as its name and its type (a str pickles as its text alone)."""
        return (Topic, (str(self), self.type))

    def of(self, node: str) -> Topic[M]:
        """The topic of one node under this one: ``EVENT.of("plant")`` is ``event/plant``."""
        return Topic(f"{self}/{node}", self.type)


STATE: Topic[JointState] = Topic("plant/state", JointState)  # plant -> controller, every step
TRUTH: Topic[PlantTruth] = Topic("plant/truth", PlantTruth)  # plant -> sensor, every step
COMMAND: Topic[Command] = Topic("controller/command", Command)  # controller -> plant
SAMPLE: Topic[SensorSample] = Topic("sensor/sample", SensorSample)  # sensor -> log only
EVENT: Topic[Event] = Topic("event", Event)  # "event/<node>": EVENT.of(node)
STATS: Topic[Stats] = Topic("stats", Stats)  # each node's counters and figures, at its end
CONTROL: Topic[RunControl] = Topic("control", RunControl)  # the orchestrator's go and stop
WRENCH_VIZ: Topic[WrenchViz] = Topic("viz/wrench", WrenchViz)  # Foxglove's force arrow
LOOP_VIZ: Topic[LoopViz] = Topic("viz/loop", LoopViz)  # Foxglove's loop-delay plot

#: Topic name (under PREFIX) -> message type, of the nodes' topics. Events are "event/<node>".
TOPICS: dict[str, type[Message]] = {
    t: t.type for t in (STATE, TRUTH, COMMAND, SAMPLE, EVENT, STATS, CONTROL)}

#: Every message type, by its name (``forcerig.JointState``: the MCAP schema's name too).
BY_TYPE: dict[str, type[Message]] = {
    m.TYPE: m for m in (JointState, PlantTruth, Command, SensorSample, Event, Stats, RunControl,
                        CanFrame, WrenchViz, LoopViz)}



def warm() -> None:
    """Make every message type's decoder now, and with it the type information msgspec
    builds on first use (its annotations evaluated: ~1 ms a type) and its encoder shares.

    A node calls it before it says it is ready: made on first use, they cost the run's
    first steps a millisecond each (the plant's decode of its first command made its step
    1 ~1.3 ms late), at the moment every node starts at once. It also encodes one message:
    the encoder's own first use (~20-30 us, measured), which every type shares.
    """
    for cls in BY_TYPE.values():
        if cls not in _DECODERS:
            _DECODERS[cls] = msgspec.json.Decoder(cls)
    RunControl(cmd="warm", send_ns=0).to_json()


@functools.cache
def json_schema_bytes(cls: type[Message]) -> bytes:
    """:meth:`Message.json_schema` as the recorder stores it (made once a type: ~1-2 ms)."""
    return json.dumps(cls.json_schema()).encode()


ALIVE = "alive"  # liveliness tokens: <prefix>/alive/<node>
LOG = "log"  # log batches: <prefix>/log/<node> (see pack_log)
RECORDER_SEEN = "recorder/seen"  # query: what the recorder holds (rig.recorder.Recorder.seen)

#: Per-step topics that reach the recorder in log batches, not one sample each.
LOGGED: frozenset[str] = frozenset({STATE, TRUTH, COMMAND, SAMPLE})
#: Logged topics that travel only in log batches (no node reads them): a reader of the
#: live rig (``forcerig echo``) takes them out of the batches.
LOG_ONLY: frozenset[str] = frozenset({SAMPLE})

_LOG_HEAD = struct.Struct("<HI")


def sent_counter(topic: str) -> str:
    """The name of a node's counter of the messages it put in its log on ``topic``.

    A node's final Stats say how many it sent (``sent_plant_state``...); the analysis holds
    the log against them, so a message lost on its way to the recorder -- the last ones
    included, which no sequence gap shows -- is counted.
    """
    return "sent_" + topic.replace("/", "_")


def pack_log(records: list[tuple[str, bytes]]) -> bytes:
    """A log batch: the records' topics and payloads, byte for byte, one after the other.

    Each record is ``uint16 len(topic) | uint32 len(payload) | topic (UTF-8) | payload``
    (little endian). The per-step messages reach the recorder this way, ~10 to a batch:
    a Zenoh sample costs its receiver ~50-100 us of CPU on this machine kind, and four
    per step to the recorder were a third of the rig's budget. The payloads are the
    very bytes sent on the per-step keys, so nothing is decoded or encoded again.
    """
    out = bytearray()
    for topic, payload in records:
        t = topic.encode()
        out += _LOG_HEAD.pack(len(t), len(payload))
        out += t
        out += payload
    return bytes(out)


def unpack_log(batch: bytes) -> list[tuple[str, bytes]]:
    """The (topic, payload) records of a log batch; ProtocolError if it is cut short."""
    out, pos, view = [], 0, memoryview(batch)
    while pos < len(batch):
        if pos + _LOG_HEAD.size > len(batch):
            raise ProtocolError(f"log batch cut short at byte {pos} of {len(batch)}")
        nt, npl = _LOG_HEAD.unpack_from(batch, pos)
        pos += _LOG_HEAD.size
        if pos + nt + npl > len(batch):
            raise ProtocolError(f"log batch cut short at byte {pos} of {len(batch)}")
        out.append((bytes(view[pos:pos + nt]).decode(), bytes(view[pos + nt:pos + nt + npl])))
        pos += nt + npl
    return out


def type_for_key(key_expr: str, prefix: str = PREFIX) -> type[Message]:
    """The message type of a key expression (``forcerig/event/plant`` -> Event)."""
    rest = key_expr[len(prefix) + 1 :] if key_expr.startswith(prefix + "/") else key_expr
    if rest in TOPICS:
        return TOPICS[rest]
    head = rest.split("/", 1)[0]
    if head in TOPICS:
        return TOPICS[head]
    raise ProtocolError(f"unknown topic {key_expr!r}; known: {sorted(TOPICS)}")
