"""What every process of the rig shares: session, signals, readiness, inputs, shutdown.

A node is ``main(config)``: it builds a :class:`NodeRuntime`, declares its inputs,
says it is ready (a Zenoh liveliness token ``<prefix>/alive/<node>``, which the
orchestrator watches: it disappears by itself if the process dies), waits for the
orchestrator's ``start`` (or starts at once when run alone), runs its loop until done
or stopped, then publishes its counters and closes everything, whatever happened.

The hot path runs no Python on Zenoh's threads: every input is an :class:`Inbox`, a
subscription whose samples Zenoh queues in a channel of its own (``FifoChannel``) and
which the loop takes at the point it needs them -- all at once (``poll``) or blocking
until one arrives (``wait``, which releases the GIL). A Python callback per message on a
Zenoh thread made every message fight the loop for the GIL (0.14-0.20 core of the demo,
measured again 2026-12-24); the one input where the wait for the loop would hide in a
hop's latency, the plant's commands (polled at its step), is stamped instead by Zenoh's
own thread as it arrives (the plant's session timestamps what comes unstamped, and the
rig's other sessions stamp nothing: no Python per message), and an input whose realtime
link the run impairs is a :class:`CallbackInbox` (its copies are due at their arrival plus
their delay: the arrival must be the sample's, not the loop's wake-up). A blocked ``wait`` cannot be
interrupted by a signal, so the body runs in a thread of its own while the main thread
takes the signals, and a stop *wakes* the inboxes with an empty sample that only this
session sees; a wait with a timeout is woken the same way by the runtime's alarm.
"""

from __future__ import annotations

import collections
import cProfile
import gc
import json
import os
import signal
import sys
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from types import FrameType
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import zenoh

from forcerig.bus.timing import sched
from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import Event, Message, Stats
from forcerig.bus.wire.session import encoding_for, open_session, wait_peers
from forcerig.errors import ProtocolError

if TYPE_CHECKING:
    from forcerig.bus.config import RunCfg

M = TypeVar("M", bound=Message)

#: Samples an inbox holds before Zenoh's thread waits for the loop (never reached: the
#: loops take their inputs every step).
INBOX_CAPACITY = 1 << 14
ALARM_PERIOD = 0.02  # s: granularity of Inbox.wait timeouts (they guard against silence)
#: Samples an inbox holds before Zenoh's thread waits for the loop (never reached: the
#: loops take their inputs every step).
PARENT_ENV = "FORCERIG_PARENT_PID"  # set by the orchestrator: the node dies with it
ORCHESTRATOR = "orchestrator"  # its liveliness token: <prefix>/alive/orchestrator
PR_SET_PDEATHSIG = 1  # prctl(2)
SIGNAL_POLL = 0.2  # s: how often the main thread turns a signal into a stop (a wake-up
# of its own: under the microVM's emulation 50/s per node cost the vcan tier its margins)
RECORD_WAIT = 10.0  # s a closing node waits for the recorder to confirm its log
ORPHAN_EXIT = 5  # s an orphaned node (its orchestrator gone) has left to live, at most
LOG_FLUSH = 0.01  # s between a node's log batches to the recorder (bus.wire.schema.pack_log)


def decoded(box: Any, payload: bytes) -> M | None:
    """An inbox's message from its payload; None for a wake-up (an empty sample from this
    session) and for a malformed one, which is counted and dropped (never kills the node)."""
    if not payload:
        return None
    try:
        return box.kind.from_json(payload)
    except ProtocolError:
        box._rt.counters[f"malformed_{box.topic}"] += 1
        return None


class Inbox(Generic[M]):
    """One input of a loop: messages of ``topic.type`` on ``<prefix>/<topic>``, taken by the loop.

    Malformed payloads (not the type's JSON, or a field of the wrong type) are counted in
    ``counters[f"malformed_{topic}"]`` and dropped. ``recv_ns`` of a message is the
    monotonic time the loop took it: for a loop that blocks waiting for its input, its
    arrival up to the loop's own wake-up. A ``stamped`` inbox (of a session opened with
    ``stamp_arrivals``) gives instead the time the sample arrived in this process, which
    Zenoh's thread stamped (its timestamp, when it is this session's own: a sample that a
    sender stamped is taken as above): for an input that a paced loop polls at its step.
    """

    def __init__(self, rt: NodeRuntime, topic: schema.Topic[M], stamped: bool = False) -> None:
        self.topic = topic
        self.kind = topic.type
        self.key = schema.key(topic, rt.prefix)
        self._rt = rt
        self._own = str(rt.session.zid()) if stamped else ""  # whose stamps are arrivals
        self._sub = rt.session.declare_subscriber(self.key,
                                                  zenoh.handlers.FifoChannel(INBOX_CAPACITY))

    def _arrival(self, sample: zenoh.Sample) -> int:
        """When ``sample`` arrived (monotonic ns): this session's stamp of it, else now."""
        now = time.monotonic_ns()
        ts = sample.timestamp if self._own else None
        if ts is None or str(ts.get_id()) != self._own:
            return now
        arrived = ts.get_time_as_ntp64().as_nanos() - (time.time_ns() - now)  # wall -> ours
        return arrived if 0 <= now - arrived < 10_000_000_000 else now
        self.deadline = 0.0  # monotonic s at which the alarm wakes a blocked wait; 0 = none

    def _decode(self, sample: zenoh.Sample) -> M | None:
        return decoded(self, sample.payload.to_bytes())

    def poll(self) -> Iterator[tuple[M, int]]:
        """Every message that has arrived since the last call, oldest first; never blocks."""
        while (sample := self._sub.try_recv()) is not None:
            msg = self._decode(sample)
            if msg is not None:
                yield msg, self._arrival(sample)

    def wait(self, timeout: float | None = None) -> tuple[M, int] | None:
        """The next message, blocking until it arrives; None once stopped or after ``timeout`` s.

        The timeout is kept to ``ALARM_PERIOD``: it is a guard against silence, not a clock.
        """
        end = None if timeout is None else time.monotonic() + timeout
        while not self._rt.stop.is_set():
            sample = self._sub.try_recv()
            if sample is None:
                if end is not None and time.monotonic() >= end:
                    return None
                self.deadline = end or 0.0
                self._rt.waiting.add(self)
                try:
                    sample = self._sub.recv()
                finally:
                    self._rt.waiting.discard(self)
                    self.deadline = 0.0
            msg = self._decode(sample)
            if msg is not None:
                return msg, self._arrival(sample)
        return None

    def wake(self) -> None:
        """Wake a blocked :meth:`wait` (an empty sample only this session receives)."""
        self._rt.session.put(self.key, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def close(self) -> None:
        """Undeclare the subscription."""
        self._sub.undeclare()


class CallbackInbox(Generic[M]):
    """An :class:`Inbox` that stamps each arrival by a Python callback on Zenoh's thread: for
    a link the run impairs, whose copies are due at their arrival plus their delay, when
    the loop's session cannot stamp them itself (the plant's does: ``stamp_arrivals``).

    Zenoh's receiving thread hands each sample to :meth:`_arrived`, which only stamps it
    (``time.monotonic_ns()``: when it arrived in this process) and queues it; the loop
    decodes it when it takes it (:meth:`poll`, :meth:`wait`). ``recv_ns`` of a message is
    its arrival, so a hop's latency is the transport's alone, and the time it then waited
    for the loop is the loop's. The callback takes the GIL from the loop per message (on
    every input of the rig it cost 0.14-0.20 core of the demo), so only an impaired
    link's input pays it. Malformed payloads are counted and dropped as :class:`Inbox` does.
    """

    def __init__(self, rt: NodeRuntime, topic: schema.Topic[M]) -> None:
        self.topic = topic
        self.kind = topic.type
        self.key = schema.key(topic, rt.prefix)
        self._rt = rt
        self._queue: collections.deque[tuple[bytes, int]] = collections.deque()
        self._ready = threading.Event()  # set by an arrival while the loop sleeps in wait
        self._sleeping = False
        self._sub = rt.session.declare_subscriber(self.key, self._arrived)

    def _arrived(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: stamp and queue (no decoding here: the loop does that)."""
        self._queue.append((sample.payload.to_bytes(), time.monotonic_ns()))
        if self._sleeping:
            self._ready.set()

    def poll(self) -> Iterator[tuple[M, int]]:
        """Every message that has arrived since the last call, oldest first, with its
        arrival time (monotonic ns); never blocks."""
        queue = self._queue
        while queue:
            payload, arrived = queue.popleft()
            msg = decoded(self, payload)
            if msg is not None:
                yield msg, arrived

    def wait(self, timeout: float | None = None) -> tuple[M, int] | None:
        """The next message and its arrival time, blocking until it arrives; None once
        stopped or after ``timeout`` s."""
        end = None if timeout is None else time.monotonic() + timeout
        queue = self._queue
        while not self._rt.stop.is_set():
            if not queue:
                self._sleeping = True
                if not queue:  # an arrival between the test and the flag set no event
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        self._sleeping = False
                        return None
                    self._ready.wait(left)
                    self._ready.clear()
                self._sleeping = False
                continue
            payload, arrived = queue.popleft()
            msg = decoded(self, payload)
            if msg is not None:
                return msg, arrived
        return None

    def wake(self) -> None:
        """Wake a blocked :meth:`wait` (it then sees the stop)."""
        self._ready.set()

    def close(self) -> None:
        """Undeclare the subscription."""
        self._sub.undeclare()


class Runtime:
    """What a node's loop uses of its runtime, whatever carries its messages.

    The counters, the sequence numbers, the events, the clean-ups and the final Stats are
    the same for a node in a process of its own (:class:`NodeRuntime`, over Zenoh) and for
    one stepped in the orchestrator's process (``bus.runtime.inproc.InprocRuntime``): a subclass
    supplies :meth:`publish` and :meth:`inbox`.
    """

    def __init__(self, name: str, prefix: str = schema.PREFIX) -> None:
        self.name = name
        self.prefix = prefix
        self.stop = threading.Event()
        self.started = threading.Event()
        self.counters: Counter[str] = Counter()
        self.values: dict[str, float] = {}
        self._seq: Counter[str] = Counter()
        self._closers: list[Callable[[], None]] = []
        self.step = -1  # for events: the node's idea of the current plant step
        self.signalled = 0  # the signal that stopped the node, 0 = none
        self.orphaned = False  # the orchestrator's token went away: it is gone
        self.scheduling: sched.Scheduling | None = None  # what run_node was granted

    def next_seq(self, topic: str) -> int:
        """The next sequence number of this node on ``topic`` (0, 1, 2, ...)."""
        s = self._seq[topic]
        self._seq[topic] = s + 1
        return s

    def publish(self, topic: schema.Topic[M], msg: M, *, wire: bool = True) -> bytes:
        """Send ``msg`` on ``topic`` (``wire=False``: to the log only); its encoding."""
        raise NotImplementedError

    def put_wire(self, topic: str, payload: bytes) -> None:
        """Send an encoded message on the wire alone (what an impaired link held at its
        sender sends when it is due: ``bus.links.linktx``; the log has it from its send)."""
        raise NotImplementedError

    def event(self, kind: str, detail: str = "", severity: str = "info") -> None:
        """Publish an Event (and print warnings/errors to stderr)."""
        self.counters[f"event_{kind}"] += 1
        if severity != "info":
            self.say(f"[{self.name}] {severity}: {kind}: {detail}")
        self.publish(
            schema.EVENT.of(self.name),
            Event(
                node=self.name,
                kind=kind,
                step=self.step,
                send_ns=time.monotonic_ns(),
                severity=severity,
                detail=detail,
            ),
        )

    def say(self, text: str) -> None:
        """A line of the node's output (a process's stdout: the run's log of the node)."""
        print(text, flush=True)

    def on_close(self, fn: Callable[[], None]) -> None:
        """Register a clean-up to run at close (CAN bus shutdown, log flush...)."""
        self._closers.append(fn)

    def run_closers(self) -> None:
        """The clean-ups registered, last first; one that fails does not stop the rest."""
        for fn in reversed(self._closers):
            try:
                fn()
            except Exception:
                traceback.print_exc()

    def final_stats(self) -> Stats:
        """The node's Stats at its end: its counters, with what it sent per logged topic
        (its seq counters, which the analysis holds against the log), and its figures."""
        for t in schema.LOGGED:
            if self._seq[t]:
                self.counters[schema.sent_counter(t)] = self._seq[t]
        return Stats(node=self.name, send_ns=time.monotonic_ns(),
                     counters=dict(self.counters), values=self.values)


class NodeRuntime(Runtime):
    """Zenoh session, stop flag, inputs, publishers and counters of one process."""

    def __init__(self, name: str, connect: str, prefix: str = schema.PREFIX,
                 stamp_arrivals: bool = False) -> None:
        super().__init__(name, prefix)
        self.stamp_arrivals = stamp_arrivals  # a stamped inbox gets each sample's arrival
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._log: list[tuple[str, bytes]] = []
        self._log_at = 0.0
        self._inboxes: list[Inbox[Message]] = []
        self.waiting: set[Inbox[Message]] = set()  # inboxes blocked in wait() right now
        self._token: zenoh.LivelinessToken | None = None
        self._gc_ready: dict[str, int] = {}  # gc_counts() when the node said it was ready
        self._orchestrator_seen = False
        self._orchestrator_gone = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        self.session = open_session(connect, stamp_arrivals=stamp_arrivals)
        # a node on another host has no parent-death signal: the orchestrator's liveliness
        # token going away tells it the run is over (a callback: it fires twice a run)
        self._orchestrator = self.session.liveliness().declare_subscriber(
            schema.key(f"{schema.ALIVE}/{ORCHESTRATOR}", prefix), self._on_orchestrator,
            history=True)
        self._control = self.inbox(schema.CONTROL)
        self._threads = [threading.Thread(target=fn, name=f"{name}-{fn.__name__}", daemon=True)
                         for fn in (self._watch_control, self._alarm)]
        for t in self._threads:
            t.start()

    # -- signals and control -------------------------------------------------------
    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        # only a flag: the main thread (run_node) does the stop. A handler that set an
        # Event could be entered again inside that Event's lock and deadlock -- and a node
        # gets the parent-death signal once per thread of its dying orchestrator
        self.signalled = self.signalled or signum

    def _on_orchestrator(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._orchestrator_seen = True
        elif self._orchestrator_seen:
            self._orchestrator_gone = True  # even while closing: nothing to wait for
            if not self.stop.is_set():
                self.orphaned = True
                self.request_stop()

    def orchestrator_lost(self) -> bool:
        """The orchestrator is gone: its token went, or the parent that started us died."""
        return self._orchestrator_gone or parent_gone()

    def request_stop(self) -> None:
        """Stop the loop: set the flag and wake every input it may be blocked on."""
        self.stop.set()
        for box in list(self._inboxes):
            try:
                box.wake()
            except zenoh.ZError:  # the session is closing
                pass

    def _watch_control(self) -> None:
        """Start and stop from the orchestrator (a thread blocked in recv costs nothing)."""
        while not self.stop.is_set():
            got = self._control.wait()
            if got is None:
                continue
            if got[0].cmd == "start":
                self.started.set()
            elif got[0].cmd == "stop":
                self.request_stop()

    def _alarm(self) -> None:
        """Wake the inboxes whose wait has timed out (every ALARM_PERIOD, 50 wake-ups/s)."""
        while not self.stop.wait(ALARM_PERIOD):
            now = time.monotonic()
            for box in list(self.waiting):
                if 0.0 < box.deadline <= now:
                    box.deadline = 0.0
                    box.wake()

    def wait_start(self, timeout: float | None = None) -> bool:
        """Block until the orchestrator says start (True) or we are stopped (False)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.started.is_set():
            if self.stop.is_set():
                return False
            if deadline is not None and time.monotonic() > deadline:
                return False
            self.started.wait(0.05)
        return not self.stop.is_set()

    # -- publish / subscribe -------------------------------------------------------

    def _publisher(self, topic: str) -> zenoh.Publisher:
        pub = self._pubs.get(topic)
        if pub is None:
            pub = self.session.declare_publisher(
                schema.key(topic, self.prefix),
                encoding=encoding_for(topic),  # once here, not per put (bench/encoding.py)
                express=True,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._pubs[topic] = pub
        return pub

    def publish(self, topic: schema.Topic[M], msg: M, *, wire: bool = True) -> bytes:
        """Publish a message on ``<prefix>/<topic>`` (express, reliable); its encoding.

        The per-step topics (``schema.LOGGED``) also go into this node's log batch, which
        reaches the recorder every LOG_FLUSH s; ``wire=False`` sends a message to the log
        only (``sensor/sample``, which no node reads).
        """
        payload = msg.to_json()
        if wire:
            self._publisher(topic).put(payload)
        if topic in schema.LOGGED:
            self._log.append((topic, payload))
            now = time.monotonic()
            if now - self._log_at >= LOG_FLUSH:
                self.flush_log(now)
        return payload

    def put_wire(self, topic: str, payload: bytes) -> None:
        """The encoded message on the wire alone (see :meth:`Runtime.put_wire`)."""
        self._publisher(topic).put(payload)

    def flush_log(self, now: float | None = None) -> None:
        """Send the log batch now (also at close: what a node sent is in the log)."""
        self._log_at = time.monotonic() if now is None else now
        if self._log:
            batch, self._log = schema.pack_log(self._log), []
            self._publisher(f"{schema.LOG}/{self.name}").put(batch)

    def inbox(self, topic: schema.Topic[M], stamped: bool = False) -> Inbox[M]:
        """An input on ``topic``, of its messages' type, read by the loop (see :class:`Inbox`;
        ``stamped``: each message's arrival in this process, by the session's own
        timestamps where the runtime was made with ``stamp_arrivals``, else by a
        :class:`CallbackInbox`)."""
        box: Inbox[M]
        if stamped and not self.stamp_arrivals:
            box = CallbackInbox(self, topic)  # type: ignore[assignment]
        else:
            box = Inbox(self, topic, stamped)
        self._inboxes.append(box)  # type: ignore[arg-type]
        return box

    def ready(self, peers: int = 3, timeout: float = 3.0,
              publishes: tuple[str, ...] = ()) -> None:
        """Declare readiness (liveliness token); the orchestrator then sends start.

        First declares the publishers of ``publishes`` (the topics the loop sends on) and
        of the log batches: declared at the first put, each cost the run's first steps
        milliseconds (the plant's step 0 was 2-4 ms late). Then waits (up to ``timeout``
        s) for direct links to ``peers`` peers -- in the rig the other two nodes and the
        orchestrator -- so that the run starts on one-hop links; a node whose peers are
        elsewhere goes on through the router.
        """
        for topic in (*publishes, f"{schema.LOG}/{self.name}"):  # before the run, not at step 0
            self._publisher(topic)
        have = wait_peers(self.session, peers, timeout)
        self.values["zenoh_peers"] = float(have)
        if self.scheduling is not None:  # before the token: the orchestrator has it at ready
            self.event("scheduling", self.scheduling.text())
        schema.warm()
        settle_heap()
        self._gc_ready = gc_counts()
        self._token = self.session.liveliness().declare_token(
            schema.key(f"{schema.ALIVE}/{self.name}", self.prefix)
        )
        print(f"[{self.name}] ready", flush=True)

    def close(self) -> None:
        """Run clean-ups, publish counters, undeclare everything, close the session.

        An orphan (its orchestrator gone) runs its clean-ups and stops there: nobody is
        left to record its counters, and Zenoh's close of a session whose LAN went with the
        orchestrator waits on the dead link (10-14 s measured, ``--hosts netns``);
        ``run_node`` then leaves the session to the kernel.
        """
        self.run_closers()
        if self.orchestrator_lost():
            self.stop.set()
            return
        # the collector's runs since the node was ready, by generation
        for k, v in gc_counts().items():
            if (ran := v - self._gc_ready.get(k, v)) > 0:
                self.counters[k] = ran
        stats = self.final_stats()
        try:
            self.flush_log()
            self.publish(schema.STATS, stats)
        except Exception:
            traceback.print_exc()
        self._wait_recorded()
        try:
            if self._token is not None:
                self._token.undeclare()
            self._orchestrator.undeclare()
            self.stop.set()
            for box in self._inboxes:
                box.wake()
            for t in self._threads:
                t.join(1.0)
            for box in self._inboxes:
                box.close()
            for pub in self._pubs.values():
                pub.undeclare()
            self.session.close()
        except Exception:
            traceback.print_exc()


    def _wait_recorded(self) -> None:
        """Close only once the recorder holds what this node logged and its Stats.

        Zenoh drops what is still queued when a session closes: a node that ended while
        its orchestrator was stopped (SIGSTOP) lost its last batches, and the run could not
        be judged. The recorder answers ``<prefix>/recorder/seen``; this waits, up to
        RECORD_WAIT, until that covers every message this node counted as sent. Without
        an orchestrator (or once it is gone) there is nothing to wait for.
        """
        if not self._orchestrator_seen:
            return
        want = {t: n for t in schema.LOGGED if (n := self.counters.get(schema.sent_counter(t)))}
        key = schema.key(schema.RECORDER_SEEN, self.prefix)
        deadline = time.monotonic() + RECORD_WAIT
        while not self.orchestrator_lost() and time.monotonic() < deadline:
            try:
                for reply in self.session.get(key, timeout=0.5):
                    if reply.ok is None:
                        continue
                    seen = json.loads(reply.ok.payload.to_bytes())
                    if self.name in seen["stats"] and all(
                            seen["topics"].get(t, 0) >= n for t, n in want.items()):
                        return
            except (zenoh.ZError, ValueError, KeyError, TypeError):
                return
            time.sleep(0.01)
        if not self.orchestrator_lost():
            print(f"[{self.name}] warning: the recorder did not confirm this node's log "
                  f"within {RECORD_WAIT:g} s", flush=True)


def settle_heap() -> None:
    """Collect once, then freeze what is left out of the collector's sight (``gc.freeze``).

    A node has made its long-lived objects by the time it is ready (the imports, DART's
    world, Zenoh's session); a collection of the oldest generation would walk them all
    in the middle of a realtime run. Once frozen they are never walked again; what the
    loop allocates is collected as before. A precaution: the Stats' gc counters showed
    no collection at all during the demos measured, frozen or not looked at before.
    """
    gc.collect()
    gc.freeze()


def gc_counts() -> dict[str, int]:
    """Collections per generation since the process started (``gc_gen0``...): a node's
    Stats say whether the collector ran during its run."""
    return {f"gc_gen{i}": int(st["collections"]) for i, st in enumerate(gc.get_stats())}


ORPHANED = 3  # exit code of a node whose orchestrator went away during the run


def exit_code(body_code: int, signalled: int, orphaned: bool = False) -> int:
    """A node's exit code: its body's, but ``128 + signal`` if a signal stopped it and
    :data:`ORPHANED` if its orchestrator went away.

    A node stopped so did not finish its run, whatever its loop returned: that must
    read as a failure, never as success (a normal end is the node's last step or the
    orchestrator's ``stop`` message).
    """
    if body_code == 0 and signalled:
        return 128 + signalled
    if body_code == 0 and orphaned:
        return ORPHANED
    return body_code


def die_with_parent() -> None:
    """Be sent SIGTERM when the orchestrator that started this node dies, however it dies.

    The orchestrator puts its PID in ``FORCERIG_PARENT_PID``; the kernel's parent-death
    signal (``prctl(PR_SET_PDEATHSIG)``) does the rest. If the orchestrator is already gone
    (it died between fork and here), the node exits at once. A node started by hand has
    no such variable and lives on its own.
    """
    if not os.environ.get(PARENT_ENV):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if parent_gone():
        raise SystemExit(128 + signal.SIGTERM)


def end_within(seconds: int) -> None:
    """End this process within ``seconds``, whatever its threads are doing then.

    The kernel's SIGALRM (its default action ends the process; ``run_node`` keeps it so)
    needs no thread of ours: it ends a process whose threads wait on a dead link or
    on each other. An alarm already due sooner is kept. For an orphan, whose parent is
    gone: it has nothing left to save, and a process left in a ``--hosts netns``
    namespace keeps that namespace alive.
    """
    left = signal.alarm(seconds)
    if 0 < left < seconds:
        signal.alarm(left)


def parent_gone() -> bool:
    """The orchestrator that started this node (``FORCERIG_PARENT_PID``) is no longer its
    parent: it died. False for a node started by hand."""
    want = os.environ.get(PARENT_ENV)
    return bool(want) and str(os.getppid()) != want


def node_priority(clock: str, base: int, below: int = 0) -> int:
    """The SCHED_FIFO priority a node asks for: ``base - below`` in realtime, else 0."""
    return max(base - below, 1) if clock == "realtime" and base > 0 else 0


def loop_scheduling(run: RunCfg, below: int = 0, paced: bool = False) -> tuple[int, int]:
    """What a node on the control loop asks for: (SCHED_FIFO priority, custom slice in us),
    both 0 under lockstep (nothing there waits on the wall clock).

    The custom slice goes to the node the wall clock paces (``paced``: the plant) only.
    Measured as a plain user (the demo, 3 runs of its 3 variants each, /proc/stat steal
    under 0.05%): with the slice on the plant, the sensor and the controller, 6-22 and up
    to 48 overruns in a variant's 3001 steps; on the plant alone, 0-10. The nodes it wakes
    each step (its state and truth go to them) preempted it, with their short slices,
    right after it published: 1-3% of its commands were then the answer to the state of
    the same step (a loop delay of 0 samples).
    """
    prio = node_priority(run.clock, run.rt_priority, below)
    return prio, run.rt_slice_us if run.clock == "realtime" and paced else 0


def body_ended(rt: Runtime, body_code: int) -> int:
    """A node's body returned ``body_code``: its exit code (:func:`exit_code`), said in
    an event (``done``, or ``stopped`` and why)."""
    code = exit_code(body_code, rt.signalled, rt.orphaned)
    if code == 0:
        rt.event("done", "finished normally")
    elif rt.signalled:
        rt.event("stopped", f"stopped by {signal.Signals(rt.signalled).name} before "
                 "the run's end", "warning")
    elif rt.orphaned:
        rt.event("stopped", "the orchestrator went away before the run's end", "warning")
        rt.say(f"[{rt.name}] the orchestrator went away: stopping")
    return code


def body_crashed(rt: Runtime, exc: BaseException) -> int:
    """A node's body raised ``exc``: its traceback printed, an ``error`` event; exit 1."""
    rt.say("".join(traceback.format_exception(exc)).rstrip())
    try:
        rt.event("error", f"{type(exc).__name__}: {exc}", "error")
    except Exception:
        pass
    return 1


def run_node(
    name: str, connect: str, body: Callable[[NodeRuntime], int],
    scheduling: tuple[int, int] = (0, 0), prefix: str = schema.PREFIX,
    stamp_arrivals: bool = False,
) -> int:
    """Run a node's body with a runtime; report a crash as an event; always close.

    ``scheduling`` (from :func:`loop_scheduling`): the SCHED_FIFO priority, else the custom
    slice, asked for before the session opens, so that Zenoh's own threads share what was
    granted (``bus.timing.sched.best``); the node says what it got on its stdout and in a
    ``scheduling`` event, which the run's header and its log carry. ``prefix`` heads
    every key of the rig the node belongs to (``--prefix``: rigs that share a router);
    ``stamp_arrivals``: its session stamps what arrives unstamped (:class:`Inbox`).
    """
    die_with_parent()
    signal.signal(signal.SIGALRM, signal.SIG_DFL)  # end_within: the kernel's own action
    zenoh.init_log_from_env_or("error")  # Zenoh's own errors into the node's log (RUST_LOG)
    granted = sched.best(*scheduling) if any(scheduling) else None
    rt = NodeRuntime(name, connect, schema.check_prefix(prefix), stamp_arrivals)
    if granted is not None:
        print(f"[{name}] scheduling: {granted.text()}", flush=True)
        rt.scheduling = granted
        rt.values["sched_fifo"] = float(granted.priority)
        rt.values["sched_slice_us"] = float(granted.slice_us)
    code = [1]

    def work() -> None:
        prof_dir = os.environ.get("FORCERIG_PROFILE_DIR")  # bench/profile.sh
        prof = cProfile.Profile(time.thread_time) if prof_dir else None  # this thread's CPU
        try:
            if prof is not None:
                prof.enable()
            code[0] = body_ended(rt, body(rt))
        except Exception as exc:
            code[0] = body_crashed(rt, exc)
        finally:
            if prof is not None and prof_dir:
                prof.disable()
                prof.dump_stats(os.path.join(prof_dir, f"{name}.prof"))

    # the body in a thread of its own (it inherits the scheduling policy and timer slack):
    # the main thread stays free to take SIGINT/SIGTERM while the loop blocks in Zenoh
    loop = threading.Thread(target=work, name=f"{name}-loop")
    try:
        loop.start()
        while loop.is_alive():
            loop.join(SIGNAL_POLL)
            if rt.orchestrator_lost():
                end_within(ORPHAN_EXIT)
            if rt.signalled and not rt.stop.is_set():
                rt.request_stop()
    finally:
        rt.request_stop()
        if rt.orchestrator_lost():
            end_within(ORPHAN_EXIT)
        loop.join(5.0)
        rt.close()
    if rt.orchestrator_lost():
        # an orphan leaves its session to the kernel: the interpreter's exit would close
        # it (and wait on a link that may be gone) and join a loop still blocked in Zenoh
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code[0])
    return code[0]
