"""The inproc transport: the nodes' messages handed over in one process, without Zenoh.

A lockstep run is deterministic by design: what each node computes at a step depends on
what the links have delivered by that step, not on when. Stepped in one process, in the
lockstep order, the plant, the sensor and the controller compute what they compute over
Zenoh, without three process hops per step (``rig.launch.inproc`` drives them).

:class:`InprocRuntime` is what a node's loop uses of its runtime (``bus.runtime.node.Runtime``):
:meth:`~InprocRuntime.publish` encodes the message to its JSON as the Zenoh runtime does,
hands the payload to the inboxes of the topic (:class:`Hub`) and to the run's log; an
:class:`InprocInbox` decodes it as ``bus.runtime.node.Inbox`` decodes a sample (a malformed
payload counted and dropped). Nothing waits: an inbox holds what was published before
the loop asks, and ``wait`` on an empty one returns None at once (nothing else in the
process could fill it meanwhile).

The CAN bus of such a run is :class:`InprocCanBus` (spec ``inproc:NAME``, opened by
``bus.can.canbus.open_can`` as any bus): python-can's in-process ``VirtualBus`` does the same
job, but copies each frame for each reader (``copy.deepcopy``: 4 copies a sample, 23% of
an inproc run's time in a profile), where nothing here writes to a frame once sent.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable, Iterator
from typing import Any, ClassVar, Generic, TextIO, TypeVar

import can

from forcerig.bus.runtime.node import Runtime, decoded
from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import Message

M = TypeVar("M", bound=Message)

#: ``sink(key, payload)``: where every message a node logs goes (the run's recorder), with
#: its key under the run's prefix, as the recorder would have it from Zenoh.
Sink = Callable[[str, bytes], None]


def recorded(topic: str) -> bool:
    """Whether the recorder of a run over Zenoh has ``topic``: the per-step topics (in
    the nodes' log batches), the events and the Stats (``rig.launch.orchestrator``'s
    RECORDED)."""
    return topic in schema.LOGGED or topic.startswith(f"{schema.EVENT}/") \
        or topic == schema.STATS


class Hub:
    """The routes of one in-process run: per topic, the inboxes that read it, and the log."""

    def __init__(self, sink: Sink, prefix: str = schema.PREFIX) -> None:
        self.sink = sink
        self.prefix = prefix
        self.routes: dict[str, list[InprocInbox[Message]]] = {}
        self._keys: dict[str, str | None] = {}  # topic -> its recorded key (None: not)

    def put(self, topic: str, payload: bytes, wire: bool) -> None:
        """One publication: to every inbox of ``topic`` (``wire``) and to the log."""
        if wire:
            for box in self.routes.get(topic, ()):
                box.queue.append(payload)
        try:
            key = self._keys[topic]
        except KeyError:  # once a topic: not a test and a key made per message
            key = self._keys[topic] = schema.key(topic, self.prefix) if recorded(topic) \
                else None
        if key is not None:
            self.sink(key, payload)


class InprocInbox(Generic[M]):
    """One input of a loop, filled by the publications of its topic in this process.

    ``recv_ns`` of a message is the monotonic time the loop took it (as for a lockstep
    loop over Zenoh: its wait for the message ends there).
    """

    def __init__(self, rt: InprocRuntime, topic: schema.Topic[M]) -> None:
        self.topic = topic
        self.kind = topic.type
        self._rt = rt
        self.queue: collections.deque[bytes] = collections.deque()

    def poll(self) -> Iterator[tuple[M, int]]:
        """Every message published since the last call, oldest first."""
        queue = self.queue
        while queue:
            msg = decoded(self, queue.popleft())
            if msg is not None:
                yield msg, time.monotonic_ns()

    def wait(self, timeout: float | None = None) -> tuple[M, int] | None:
        """The next message; None at once if none is there (in one process nothing else
        could publish it while this waits)."""
        return next(self.poll(), None)

    def wake(self) -> None:
        """Nothing to wake: a wait never blocks."""

    def close(self) -> None:
        """Forget what was not taken."""
        self.queue.clear()


class InprocRuntime(Runtime):
    """A node's runtime in the driver's process: its messages go through a :class:`Hub`.

    It is started at once (``wait_start`` is True) and ready when made; :meth:`close` runs
    the node's clean-ups and logs its Stats, as the Zenoh runtime's close does.
    """

    def __init__(self, name: str, hub: Hub, out: TextIO | None = None) -> None:
        """``out``: where the node's output goes (its log file; None: stdout)."""
        super().__init__(name, hub.prefix)
        self.hub = hub
        self.out = out
        self.started.set()
        self._inboxes: list[InprocInbox[Message]] = []

    def say(self, text: str) -> None:
        """A line of the node's output, into its log file."""
        if self.out is None:
            super().say(text)
        else:
            print(text, file=self.out, flush=True)

    def publish(self, topic: schema.Topic[M], msg: M, *, wire: bool = True) -> bytes:
        """Encode ``msg`` (its JSON, as on the wire) and hand it over; its encoding."""
        payload = msg.to_json()
        self.hub.put(str(topic), payload, wire)
        return payload

    def inbox(self, topic: schema.Topic[M], stamped: bool = False) -> InprocInbox[M]:
        """An input on ``topic`` (``stamped`` means nothing here: a message is taken the
        moment the loop asks, and only lockstep runs in one process)."""
        box: InprocInbox[M] = InprocInbox(self, topic)
        self.hub.routes.setdefault(str(topic), []).append(box)  # type: ignore[arg-type]
        self._inboxes.append(box)  # type: ignore[arg-type]
        return box

    def ready(self, peers: int = 3, timeout: float = 3.0,
              publishes: tuple[str, ...] = ()) -> None:
        """Nothing to declare: the driver steps the node when it is made."""

    def wait_start(self, timeout: float | None = None) -> bool:
        """Started from the beginning (False once stopped)."""
        return not self.stop.is_set()

    def request_stop(self) -> None:
        """Stop the node's loop."""
        self.stop.set()

    def close(self) -> None:
        """Run the node's clean-ups (its CAN bus...), then log its Stats."""
        self.run_closers()
        self.publish(schema.STATS, self.final_stats())
        for box in self._inboxes:
            box.close()
        self.stop.set()


class InprocCanBus(can.BusABC):
    """A CAN bus between the buses of one channel in this process, for one thread.

    A frame sent is stamped (``timestamp``: the wall time of the send, as python-can's
    virtual bus stamps it) and handed, the same object, to every other bus of the channel:
    a sender makes each frame anew and never writes to it again, and a reader only reads.
    ``recv`` never waits: in one thread nothing could arrive meanwhile.
    """

    _channels: ClassVar[dict[str, list[InprocCanBus]]] = {}

    def __init__(self, channel: str, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"inproc:{channel}"
        self._name = channel
        self._queue: collections.deque[can.Message] = collections.deque()
        self._peers = self._channels.setdefault(channel, [])
        self._peers.append(self)
        self._open = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Stamp ``msg`` and hand it to the channel's other buses."""
        if not self._open:
            raise can.CanOperationError(f"inproc CAN bus {self._name} is shut down")
        msg.timestamp = time.time()
        for bus in self._peers:
            if bus is not self:
                bus._queue.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._open:
            raise can.CanOperationError(f"inproc CAN bus {self._name} is shut down")
        queue = self._queue
        return (queue.popleft() if queue else None), False

    def shutdown(self) -> None:
        """Leave the channel (the last bus out removes it)."""
        if self._open:
            self._open = False
            self._peers.remove(self)
            if not self._peers:
                self._channels.pop(self._name, None)
        super().shutdown()
