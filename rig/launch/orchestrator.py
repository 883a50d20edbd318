"""Runs one experiment: router, CAN bus, three processes, recorder, supervision.

Each child runs in its own process group, so the terminal's Ctrl-C reaches only the
orchestrator, which then stops the children itself (SIGINT to each group, SIGKILL to
what is left after a grace period): no process outlives a command. Readiness is
awaited on Zenoh liveliness tokens (no fixed sleeps); a token that disappears, or a
child that exits early, stops the run within a second with the child's name, exit
code and last words, and a non-zero exit. The MCAP file is finished in every case.

The router is the run's own (on loopback, and where ``--listen`` says) or an existing
one (``--router``); every key is under the run's prefix (``--prefix``), so that rigs on
one router do not cross. While it runs, a state file in ``runs/.live`` says where its
router is, for ``forcerig topics`` and ``echo`` (``rig/recording/watch.py``).

With ``Setup(hosts="netns")`` (``--hosts netns``) the run is spread over network hosts made
for it (``rig/launch/hosts.py``): the plant on one, the controller and the sensor with their
CAN bus on another, the router where ``router_host`` says, the recorder here; the
hosts are removed after the run, however it ends.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO, TypeVar

import can
import zenoh
from tqdm import tqdm

from forcerig.bus.can.canbus import CanInput, open_can, resolve_can_spec, vcan_available
from forcerig.bus.can.canloop import FLAG_EXTENDED
from forcerig.bus.runtime.node import ORCHESTRATOR, PARENT_ENV, node_priority
from forcerig.bus.timing import sched
from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import Event, RunControl
from forcerig.bus.wire.session import (
    JSON,
    endpoint_host_port,
    is_loopback,
    open_session,
    wait_peers,
    wait_router,
)
from forcerig.errors import (
    LAW_EXIT,
    BusError,
    ChildFailedError,
    ConfigError,
    RigError,
    RigTimeoutError,
)
from forcerig.rig import scenario
from forcerig.rig.launch import forks, machine
from forcerig.rig.launch.hosts import NODE_HOST, Hosts, HostsError
from forcerig.rig.launch.machine import HostWindow
from forcerig.rig.launch.setup import NODES, Setup
from forcerig.rig.recording.recorder import LiveSink, Recorder, add_view
from forcerig.rig.recording.viz import Viz
from forcerig.rig.recording.watch import LIVE_DIR, LiveFile, write_live
from forcerig.rig.scenario import Scenario
from forcerig.sensor.protocol import DBC_PATH, DBC_RESOURCE

#: The kernels a run of this process has described in its header (once is enough).
_KERNEL_SAID: set[tuple[str, str]] = set()

T = TypeVar("T")
#: s: importing dartpy under the vcan tier's emulation is slow, and slower on a busy host
#: (CI saw 120 s run out); a node that dies before it is ready is said at once
READY_TIMEOUT = 300.0
GRACE = 3.0  # s between SIGINT and SIGKILL
HOST_SAMPLE_PERIOD = 0.5  # s between looks at the machine during a realtime run
#: What the recorder subscribes to (the per-step topics arrive in the log batches).
RECORDED = (f"{schema.LOG}/*", f"{schema.EVENT}/*", schema.STATS, schema.CONTROL)
BUS_EXIT_GRACE = 1.0  # s a bus process whose CAN hub hung up on the recorder may take to exit
#: s between the recorder's drains of what has queued. Short, so that each drain's Python
#: is short: a drain of 20 ms of the rig's traffic took ~1-2 ms of CPU in one piece, and a
#: kernel trace (sched_switch) of a plain user's run showed the plant, preempted at a
#: publish, waiting behind it that long for its CPU while the other CPU stayed idle.
DRAIN_PERIOD = 0.004
#: Zenoh samples each recorded key may hold for the recorder (a log batch is ~5 KB): a
#: recorder that falls behind drops the oldest, and counts them from the senders' seq.
RECORDER_QUEUE = 4096
#: The recorder's SCHED_FIFO priority in realtime, below the rig's base priority: under
#: the plant (the base, it keeps the loop's timing) and the bus (base - 2), above the
#: sensor and the controller (base - 5) and everything else on the machine -- at normal
#: priority it got ~0.05 core of a saturated 2-core machine, fell 50 s behind in 2
#: minutes and grew 3.5 MB/s; at priority 1, under every node, it lost 38% of the states.
RECORDER_BELOW = 3
RECORDER_DRAIN_WAIT = 10.0  # s the recording threads may take to write what is queued
EXTERNAL_GRACE = 1.0  # s an external node's done may arrive after its token went
ROUTER_WAIT = 5.0  # s for an existing router (--router) to answer


@dataclass
class RunResult:
    """What a run produced and how it ended."""

    out: Path
    ok: bool
    can_spec: str
    endpoint: str
    wall_s: float
    failure: str = ""
    counts: dict[str, int] = field(default_factory=dict)
    events: list[Event] = field(default_factory=list)
    missing: dict[str, int] = field(default_factory=dict)  # never reached the recorder
    law_error: str = ""  # the controller's law failed (a LawError): what is wrong
    # realtime: what each process was granted (bus.timing.sched's words), the machine over the
    # run's steady part and the cores the rig's own processes used in it (the causes of
    # a missed timing are judged from these: rig.launch.machine.causes)
    scheduling: dict[str, str] = field(default_factory=dict)
    host: HostWindow | None = None
    rig_cores: float | None = None


class TerminatedError(Exception):
    """SIGTERM to the orchestrator."""


def _raise_terminated(_signum: int, _frame: object) -> None:
    raise TerminatedError()


def _note_signal(signum: int, _frame: object) -> None:
    print(f"[rig] signal {signum} during clean-up: finishing the clean-up first",
          file=sys.stderr, flush=True)


@contextlib.contextmanager
def run_signals() -> Iterator[Callable[[], None]]:
    """SIGTERM raises (as Ctrl-C does) while a run is set up and runs; the block gets a
    ``shield`` to call when its clean-up begins, from which on both signals are only noted.
    The handlers before are back after the block. Off the main thread: nothing to do."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    old_term = signal.signal(signal.SIGTERM, _raise_terminated)
    old_int = signal.getsignal(signal.SIGINT)

    def shield() -> None:
        signal.signal(signal.SIGINT, _note_signal)
        signal.signal(signal.SIGTERM, _note_signal)

    try:
        yield shield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


class _StopAll:
    """The stop of a run's nodes, begun once: the ``stop`` broadcast, SIGINT to each node's
    process group, and from then ``GRACE`` s for all of them together to end; each child's
    own clean-up waits against that one deadline (``Orchestrator._child``)."""

    def __init__(self, orch: Orchestrator, session: zenoh.Session, prefix: str) -> None:
        self.orch, self.session, self.prefix = orch, session, prefix
        self.deadline = math.inf
        self.begun = False

    def __call__(self) -> None:
        """Begin the stop (again: nothing)."""
        if self.begun:
            return
        self.begun = True
        with contextlib.suppress(Exception):
            self.session.put(f"{self.prefix}/control",
                             RunControl("stop", time.monotonic_ns()).to_json(), encoding=JSON)
        for p in self.orch.children.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGINT)
        self.deadline = time.monotonic() + GRACE


def exit_cause(code: int) -> str:
    """How a child ended, in words: ``killed by SIGKILL``, ``stopped by SIGTERM``, ..."""
    def name(sig: int) -> str:
        try:
            return signal.Signals(sig).name
        except ValueError:
            return f"signal {sig}"

    if code < 0:
        return f"killed by {name(-code)}"
    if code > 128 and code - 128 in {s.value for s in signal.Signals}:
        return f"stopped by {name(code - 128)} (exit code {code})"
    if code == LAW_EXIT:
        return f"stopped: its control law failed (exit code {code})"
    return f"exited with code {code}"


def _tail(path: Path, n: int = 6) -> str:
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join("    " + ln for ln in lines[-n:])


class CanRecording:
    """The recorder's own connection to the CAN bus, read in bulk by the recording thread.

    The loopback hub's records are taken as they are (``LoopbackBus.recv_records``: no
    can.Message per frame, which with python-can's recv was most of the recorder's CAN
    cost); another bus goes through python-can.
    """

    def __init__(self, bus: can.BusABC, spec: str, name: str = "") -> None:
        """``name``: the bus's name in the log (its channel ``can/<name>``; default the
        spec's, ``loopback`` for the rig's hub)."""
        self.bus = bus
        self.spec = spec
        self.name = name or (spec.split(":", 1)[0] if spec.startswith("loopback") else spec)
        self._raw = getattr(bus, "recv_records", None)
        self._frames = CanInput(bus)

    def take(self, recorder: Recorder) -> int:
        """Write what has arrived to ``recorder``; how many frames (0: none were there)."""
        now = time.monotonic_ns()
        if self._raw is not None:
            got = self._raw()
            if got:
                recorder.on_can_frames(
                    [(ts, aid, bool(flags & FLAG_EXTENDED), length, data)
                     for ts, aid, flags, length, data in got], now, self.name)
            return len(got)
        msgs = self._frames.drain()
        if self._frames.errors:
            self._frames.errors = 0
            raise BusError("reading the bus failed")
        for msg, recv_ns in msgs:
            recorder.on_can(msg, recv_ns, self.name)
        return len(msgs)

    def close(self) -> None:
        """Leave the bus."""
        with contextlib.suppress(Exception):
            self.bus.shutdown()


def new_recorder(scen: Scenario, out: Path, prefix: str, live: LiveSink | None
                 ) -> tuple[Recorder, Viz | None]:
    """A run's recorder: its time base from the scenario's clock, Foxglove's view of the
    arm, the live server if asked for, and the URDF and the DBC in the file; with the view
    to add to the finished log (realtime, not watched live: drawing the arm during the run
    would take CPU from the loops), else None."""
    run = scen.run
    arm = scenario.arm(scen)  # its URDF as the rig loads it: what the view draws
    viz = Viz.for_scenario(scen, arm.urdf, f"{arm.file}", prefix, run.viz_rate) \
        if run.viz_rate else None
    after = viz if run.clock == "realtime" and live is None else None
    rec = Recorder(out, prefix, clock=run.clock, dt=run.dt, viz=None if after else viz,
                   live=live)
    rec.attach(f"{arm.name}.urdf", "application/xml", arm.urdf.encode())
    rec.attach(DBC_RESOURCE, "text/x-dbc", DBC_PATH.read_bytes())
    return rec, after


def write_metadata(recorder: Recorder, scen: Scenario, *, can: str, prefix: str,
                   transport: str = "zenoh", zenoh: str = "", router: str = "spawned",
                   listen: tuple[str, ...] = (), topology: dict[str, Any] | None = None
                   ) -> None:
    """A run's records: its scenario and set-up (the transport that carried its messages:
    ``zenoh``, or ``inproc`` for a lockstep run stepped in one process), its hosts, its
    links' impairments."""
    recorder.metadata("forcerig", {
        "scenario": scen.to_dict(), "seed": str(scen.run.seed),
        "clock": scen.run.clock, "transport": transport, "can": can, "zenoh": zenoh,
        "prefix": prefix, "router": router, "listen": json.dumps(list(listen)),
        "source": scen.source, "started_unix_ns": str(time.time_ns()),
    })
    recorder.metadata("hosts", {"topology": json.dumps(topology or {"kind": "loopback"})})
    # what the network does to each link, resolved, and the seed that replays it
    recorder.metadata("impairments", {
        "seed": str(scen.run.seed),
        **{link: json.dumps(dataclasses.asdict(imp))
           for link, imp in scen.link.impairments.items()},
    })


class Orchestrator:
    """One run of a scenario across the rig's processes."""

    def __init__(
        self,
        scen: Scenario,
        out: Path,
        setup: Setup | None = None,
        *,
        progress: bool = True,
        log: TextIO = sys.stderr,
        live: LiveSink | None = None,
    ) -> None:
        """``setup``: how the run's processes meet (``rig.launch.setup.Setup``: the router,
        the key prefix, the CAN bus, the nodes started elsewhere, the hosts; default: all
        on this machine's loopback); ``live``: where every record goes as well as the log
        (``rig.recording.liveview.LiveServer``)."""
        setup = setup or Setup()
        self.setup = setup
        self.scen = scen
        self.out = out
        self.can_choice = setup.can or scen.link.can_bus
        self.prefix = setup.prefix  # the head of every key of the run: said often
        self.net: Hosts | None = (
            Hosts.attach(setup.hosts_attach) if setup.hosts and setup.hosts_attach
            else Hosts(setup.router_host) if setup.hosts else None)
        self.live_dir = LIVE_DIR  # where the run's state file goes (forcerig topics)
        self.progress = progress
        self.log = log
        self.logdir = out.with_suffix(".logs")
        self.children: dict[str, subprocess.Popen[bytes] | forks.ForkedNode] = {}
        self.alive: set[str] = set()
        self.gone: set[str] = set()
        self.gone_at: dict[str, float] = {}  # when each token went (monotonic s)
        self.events: list[Event] = []
        self._lock = threading.Lock()
        self.hub: subprocess.Popen[bytes] | None = None
        self.can_proc: subprocess.Popen[bytes] | None = None  # the CAN hub on its own host
        self.hub_clients = 0
        self.live = live
        self._view_after: Viz | None = None  # realtime: Foxglove's view, after the run
        self.can_hub = False
        self.can_spec = ""  # the resolved CAN bus, once the bus is up
        self._session: zenoh.Session | None = None
        self._stop_recording = threading.Event()
        self.recording_error = ""  # a recorder thread that lost its input during the run
        self._threads: list[threading.Thread] = []
        self._can_recording: CanRecording | None = None  # the recorder's CAN bus
        self._rt = False  # this thread holds the recorder's SCHED_FIFO priority
        # what each process of the run was granted (bus.timing.sched), as it says: the recorder's
        # here, the bus process's on its stdout, the nodes' in their scheduling events
        self.scheduling: dict[str, str] = {}
        self._tids: set[str] = set()  # this process's threads before the recorder's window
        self._recorder_sched: sched.Scheduling | None = None
        self.host: tuple[machine.HostWindow, float] | None = None  # realtime: over the run
        self.endpoint = ""  # the run's Zenoh router, once the bus is up
        self.failure = ""  # why the run failed, the first reason given ("": it did not)

    def say(self, text: str) -> None:
        """Print a line of the run's output."""
        print(f"[rig] {text}", file=self.log, flush=True)

    # -- callbacks ------------------------------------------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
                self.gone.add(name)
                self.gone_at.setdefault(name, time.monotonic())

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = Event.from_json(sample.payload.to_bytes())
        except Exception:
            return
        with self._lock:
            self.events.append(ev)

    # -- children -------------------------------------------------------------------
    def _spawn(self, name: str, endpoint: str, cfg_path: Path, can_spec: str) -> None:
        cmd = [sys.executable, "-m", "forcerig.rig.cli", "node", name, "--connect", endpoint,
               "--config-json", str(cfg_path), "--can", can_spec, "--prefix", self.prefix]
        if not is_loopback(endpoint_host_port(endpoint)[0]):
            cmd.append("--allow-remote")  # --router elsewhere, allowed by the user
        self.logdir.mkdir(parents=True, exist_ok=True)
        out = (self.logdir / f"{name}.log").open("wb")
        env = self._node_env()
        if self.net is not None:
            cmd = self.net.command(NODE_HOST[name], cmd)  # nsenter: it runs on its host
        # a process group of its own (the terminal's Ctrl-C is not its: the orchestrator
        # stops it, in order) but this session: the kernel's autogroup puts a session's
        # processes into one scheduling group, so the rig's processes and threads weigh
        # against each other as their priorities say (a node's slice, the recorder's
        # SCHED_IDLE). In sessions of their own, each was a group as heavy as any other,
        # and what is off the loop took the plant's CPU for ms at a time (bus.timing.sched).
        if self.net is None and forks.enabled():
            # forked from the warmed server: the same process as the Popen below, without
            # its interpreter's start and imports (rig.launch.forks)
            out.close()
            self.children[name] = forks.server(env, os.getcwd()).spawn(
                cmd[3:], env, os.getcwd(), self.logdir / f"{name}.log", shlex.join(cmd))
            return
        self.children[name] = subprocess.Popen(
            cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            process_group=0, env=env,
        )
        out.close()

    @staticmethod
    def _node_env() -> dict[str, str]:
        """A node's environment: this process's, unbuffered, and this process's PID, with
        which the node dies with this process, however it dies
        (bus.runtime.node.die_with_parent)."""
        return dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})

    def _dead_bus(self, grace: float) -> str | None:
        """The bus process (or the CAN hub's) that ended, waiting up to ``grace`` s each."""
        for proc, what in ((self.hub, "bus (Zenoh router, CAN hub)"),
                           (self.can_proc, "bus (the CAN hub on the controller's host)")):
            if proc is None:
                continue
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(grace)
            if (code := proc.poll()) is not None:
                return f"{what} {exit_cause(code)}"
        return None

    def _dead_child(self) -> str | None:
        """The first child that ended badly (or lost its token) while it should run.

        A node exits 0 only when it has done its run (its last step, or the orchestrator's
        ``stop``); a signal gives ``128 + signal`` (``bus.runtime.node.exit_code``), so a SIGTERM
        is a failure like any other. The bus process ending at any time is one too.
        """
        if (bus := self._dead_bus(0.0)) is not None:
            return bus
        if self.recording_error:
            # the recorder sees a hub close its connection before the hub's process has
            # quite exited: a bus process that is ending is the cause, and is named
            return self._dead_bus(BUS_EXIT_GRACE) or self.recording_error
        for name, p in self.children.items():
            code = p.poll()
            if code is not None and code != 0:
                return f"{name} {exit_cause(code)}:\n{_tail(self.logdir / f'{name}.log')}"
        with self._lock:
            done = {e.node for e in self.events if e.kind == "done"}
            # an external node says done, then closes: the two can arrive in either
            # order, so a token gone without done counts only after a grace second
            lost = [n for n in self.gone if n in self.setup.external and n not in done
                    and time.monotonic() - self.gone_at.get(n, 0.0) > EXTERNAL_GRACE]
            errors = [e for e in self.events if e.severity == "error"]
        if lost:
            return f"{lost[0]} (external) left the rig"
        if errors:
            e = errors[0]
            return f"{e.node} reported {e.kind}: {e.detail}"
        return None

    # -- the run --------------------------------------------------------------------
    def _recorder_priority(self, on: bool) -> str:
        """Give this thread the recorder's SCHED_FIFO priority (realtime only), or take it back.

        Zenoh's threads of the session opened meanwhile, and the recording threads started
        meanwhile, inherit it; the nodes are spawned after it is taken back. Says what was
        granted ("" when nothing was asked).
        """
        prio = node_priority(self.scen.run.clock, self.scen.run.rt_priority, RECORDER_BELOW)
        if prio <= 0:
            return ""
        if on:
            granted = sched.best(prio, 0)
            self._rt = granted.realtime
            self._recorder_sched = granted
            self.scheduling["recorder"] = granted.text()
            self._tids = set(os.listdir("/proc/self/task"))
            return granted.text()
        if self._rt:
            sched.drop_realtime()
            self._rt = False
        else:  # no SCHED_FIFO: what the window made (Zenoh's threads, ours) gives way
            gave = [sched.give_way(int(tid))
                    for tid in set(os.listdir("/proc/self/task")) - self._tids]
            if gave and self._recorder_sched is not None:
                self.scheduling["recorder"] = dataclasses.replace(
                    self._recorder_sched, nice=min(n for n, _ in gave),
                    idle=all(i for _, i in gave)).text()
        return ""

    def _start_bus(self, can_hub: bool) -> tuple[str, str | None]:
        """Start the bus process (router, CAN hub); returns their addresses.

        With ``--router`` it runs the CAN hub alone (none at all where the CAN bus is
        SocketCAN), and the nodes use that router. Across hosts (``--hosts netns``) the
        router runs on its host, listening on that host's address, and the CAN hub on
        the controller's host (one process where the two are the same host).
        """
        if self.setup.router and not can_hub:
            return self.setup.router, None
        prio = node_priority(self.scen.run.clock, self.scen.run.rt_priority, 2)
        nice = sched.OFF_LOOP_NICE if self.scen.run.clock == "realtime" else 0
        base = [sys.executable, "-m", "forcerig.bus.busproc", "--priority", str(prio),
                "--nice", str(nice)]
        if self.net is not None:
            on = self.net.router_on
            both = can_hub and on == "controller"
            self.hub, said = self._launch_bus(self.net.command(on, [
                *base, "--host", self.net.address(on), "--port", str(self.setup.port),
                *(["--can-hub"] if both else [])]), zenoh_=True, can_hub=both)
            if can_hub and not both:
                self.can_proc, hub_said = self._launch_bus(self.net.command("controller", [
                    *base, "--no-zenoh", "--can-hub"]), zenoh_=False, can_hub=True)
                said.update(hub_said)
            return said["ZENOH"], said.get("CANHUB")
        cmd = [*base, "--port", str(self.setup.port)] + (["--can-hub"] if can_hub else [])
        cmd += ["--no-zenoh"] if self.setup.router else [f"--listen={e}" for e in self.setup.listen]
        self.hub, said = self._launch_bus(cmd, zenoh_=not self.setup.router, can_hub=can_hub)
        if self.setup.router:
            said["ZENOH"] = self.setup.router
        return said["ZENOH"], said.get("CANHUB")

    def _launch_bus(self, cmd: list[str], *, zenoh_: bool, can_hub: bool
                    ) -> tuple[subprocess.Popen[bytes], dict[str, str]]:
        """Start one bus process; the addresses it says (ZENOH, CANHUB), and a thread that
        follows its CAN hub's client count."""
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                process_group=0)  # as the nodes (_spawn): the rig's group
        assert proc.stdout is not None
        said: dict[str, str] = {}
        for _ in range(int(can_hub) + int(zenoh_)):
            line = proc.stdout.readline().decode()
            words = line.split()
            if words[:1] == ["ERROR"]:  # e.g. a --listen address taken or not of this host
                raise BusError(f"the bus process did not start: {line[6:].strip()}")
            if len(words) != 2 or words[0] not in ("ZENOH", "CANHUB"):
                raise ChildFailedError(f"the bus process did not start (said {words!r})")
            said[words[0]] = words[1]

        def watch() -> None:
            assert proc.stdout is not None
            for raw in proc.stdout:
                words = raw.decode().split()
                if words[:1] == ["CLIENTS"]:
                    self.hub_clients = int(words[1])
                elif words[:1] == ["SCHED"]:
                    self.scheduling["bus"] = raw.decode().strip()[6:]

        threading.Thread(target=watch, name="bus-stdout", daemon=True).start()
        return proc, said

    def _stop_hub(self) -> None:
        for proc in (self.can_proc, self.hub):
            if proc is None:
                continue
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
                try:
                    proc.wait(GRACE)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
            assert proc.stdin is not None
            proc.stdin.close()

    def _record(self, session: zenoh.Session, recorder: Recorder, keys: list[str]) -> None:
        """Write every Zenoh message and CAN frame to the recorder from one thread of ours.

        FIFO handlers, not callbacks: a Python callback would make the session's own
        threads wait for the GIL, and every hop of the rig would pay for the recorder. The
        thread wakes every DRAIN_PERIOD and takes all that has queued, the CAN bus first
        and then Zenoh (so that, under lockstep, a frame is held until the state after
        it): woken once per message, the recorder cost more than any node, and one thread
        for both inputs wakes half as often as a thread each (a record's time is its
        sender's, so waiting a few ms changes nothing in the log). The thread runs at
        normal priority: the session's Zenoh threads keep the recorder's SCHED_FIFO (a
        node's reliable publisher must never wait for us), but the Python work of writing
        the file gives way to the loops it records.
        """
        subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(RECORDER_QUEUE))
                for k in keys]
        can_in = self._can_recording

        def drain() -> None:
            nonlocal can_in
            with contextlib.suppress(PermissionError, OSError):  # this thread only
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            try:
                while True:
                    stopping = self._stop_recording.wait(DRAIN_PERIOD)
                    if can_in is not None:
                        try:
                            while can_in.take(recorder):
                                pass
                        except (BusError, can.CanError, OSError) as exc:  # say so, go on
                            if not self._stop_recording.is_set():
                                self.recording_error = ("the CAN recorder lost the bus "
                                                        f"({can_in.spec}): {exc}")
                            can_in.close()
                            can_in = None
                    for sub in subs:
                        while (sample := sub.try_recv()) is not None:
                            recorder.on_zenoh(str(sample.key_expr), sample.payload.to_bytes())
                    recorder.tick()
                    if stopping:
                        break  # stopped and drained
            finally:
                if can_in is not None:
                    can_in.close()
                for sub in subs:
                    sub.undeclare()

        t = threading.Thread(target=drain, name="recorder", daemon=True)
        t.start()
        self._threads.append(t)

    def _record_can(self, spec: str) -> None:
        """Join the CAN bus as one more node on it, for the recording thread to read.

        Across hosts the bus is the controller's: its socket is made there (a socket
        stays in the namespace it was made in, whichever thread then reads it).
        """
        bus = self._on_host("controller", lambda: open_can(spec)) if self.net else open_can(spec)
        self._can_recording = CanRecording(bus, spec)

    def _on_host(self, host: str, fn: Callable[[], T]) -> T:
        """``fn()`` called from a thread of its own on ``host`` (``rig.hosts``): the
        sockets it makes are that host's."""
        assert self.net is not None
        net = self.net
        box: list[T] = []
        err: list[BaseException] = []

        def call() -> None:
            try:
                net.enter(host)
                box.append(fn())
            except BaseException as exc:  # handed to the caller
                err.append(exc)

        t = threading.Thread(target=call, name=f"on-{host}")
        t.start()
        t.join()
        if err:
            raise err[0]
        return box[0]

    def _can_across_hosts(self) -> tuple[bool, str]:
        """The CAN bus on the controller's host: (loopback hub?, the spec before the hub's
        address). A vcan made there where this kernel has one and the choice allows it."""
        assert self.net is not None
        choice = self.can_choice
        if choice == "loopback":
            return True, "loopback"
        name = choice.split(":", 1)[1] if choice.startswith("socketcan:") else "vcan0"
        if choice == "auto" or choice.startswith("socketcan:"):
            if self.net.make_vcan(name):
                return False, f"socketcan:{name}"
            if choice != "auto":
                raise ConfigError(f"option.can {choice}: this kernel has no vcan to make on the "
                                  "controller's host; allowed here: auto, loopback")
            return True, "loopback"
        raise ConfigError(f"option.can {choice}: across hosts the CAN bus is made on the "
                          "controller's host; allowed: auto, loopback, socketcan:vcanN")

    def _check_prefix_free(self) -> None:
        """Refuse a shared router (``--router``) where another rig runs under this prefix.

        Two rigs under one prefix cross without an error anywhere: tried, each log held
        both controllers' commands and six nodes' Stats, and both verdicts still read
        REPRODUCED. Another rig's orchestrator token under the prefix gives it away. The
        router is asked, by a client session of a moment: the run's peer session, just
        opened, answered an empty list before the router's declarations reached it.
        """
        key = schema.key(f"{schema.ALIVE}/{ORCHESTRATOR}", self.prefix)
        ask = open_session(self.setup.router, mode="client")
        try:
            taken = any(r.ok is not None for r in ask.liveliness().get(key, timeout=2.0))
        finally:
            ask.close()
        if taken:
            raise BusError(f"option.prefix {self.prefix}: another rig runs under this prefix on "
                           f"the router {self.setup.router}; give this one another option.prefix")

    def _write_live(self, endpoint: str) -> LiveFile | None:
        """The run's state file (``forcerig topics`` and ``echo`` find the rig by it); a
        folder that cannot be written costs the run nothing but that."""
        try:
            return write_live(directory=self.live_dir, endpoint=endpoint, prefix=self.prefix,
                              scenario=self.scen.run.id, clock=self.scen.run.clock,
                              log=str(self.out), listen=self.setup.listen,
                              router="external" if self.setup.router else "spawned",
                              started_unix_ns=time.time_ns())
        except OSError as exc:
            self.say(f"no state file in {self.live_dir} ({exc}): forcerig topics needs --port")
            return None

    def _new_recorder(self, prefix: str) -> Recorder:
        """The run's recorder (:func:`new_recorder`); in realtime, Foxglove's view waits for
        the end of the run, unless it is watched live."""
        rec, self._view_after = new_recorder(self.scen, self.out, prefix, self.live)
        return rec

    def run(self) -> RunResult:
        """Run the scenario; always cleans up; never raises for a child's failure.

        Each resource the run takes (the hosts, the bus process, the session, its token,
        the recorder's CAN bus and threads, the state file, the subscriptions, each child)
        is registered on one ``ExitStack`` the moment it is taken, so the clean-up is the
        reverse of the set-up by construction, and a set-up cut short anywhere releases
        exactly what it had taken. A second Ctrl-C or SIGTERM during the clean-up is noted,
        not raised: cut short, it left the bus process and Zenoh's threads behind.
        """
        t0 = time.monotonic()
        self.failure = ""
        recorder = self._new_recorder(self.prefix)
        with run_signals() as shield:
            stack = contextlib.ExitStack()
            try:
                self._set_up_and_run(stack, recorder)
            except KeyboardInterrupt:
                self._fail("interrupted (Ctrl-C)")
            except TerminatedError:
                self._fail("terminated (SIGTERM)")
            except (RigError, OSError) as exc:
                self._fail(f"{type(exc).__name__}: {exc}")
            finally:
                shield()
                stack.close()
        return RunResult(self.out, not self.failure, self.can_spec or self.can_choice,
                         self.endpoint, time.monotonic() - t0, self.failure,
                         dict(recorder.counts), list(self.events), recorder.missing,
                         self._law_error(self.failure), dict(self.scheduling),
                         *(self.host or (None, None)))

    def _fail(self, why: str) -> None:
        """The run failed: the first reason given is the one it says."""
        self.failure = self.failure or why

    def _set_up_and_run(self, stack: contextlib.ExitStack, recorder: Recorder) -> None:
        """Take the run's resources in order, each registered on ``stack``; run it."""
        prefix = self.prefix
        stack.callback(self._close_log, recorder)  # last: it says the run's failure
        spec = self.can_choice
        if self.net is not None:
            stack.enter_context(self._hosts_up())
            hub, spec = self._can_across_hosts()
        else:
            hub = spec == "loopback" or (spec == "auto" and not vcan_available())
        self.can_hub = hub
        if self.net is None and set(self.setup.external) != set(NODES):
            forks.warm_up(self._node_env())  # the nodes' server imports while the bus starts
        stack.callback(self._stop_hub)  # what of the bus process started, if it fails
        endpoint, hub_address = self._start_bus(hub)
        self.endpoint = endpoint
        with self._recorder_priority_window():
            # the session's threads and the recorder's inherit this thread's priority
            session = open_session(endpoint)
            stack.callback(session.close)
            self._session = session
            if self.setup.router and not wait_router(session, ROUTER_WAIT):
                raise BusError(f"option.router {endpoint}: no Zenoh router answered there "
                               f"within {ROUTER_WAIT:g} s (is it running, and is it a "
                               "router?)")
            if self.setup.router:
                self._check_prefix_free()
            # nodes elsewhere stop when this token goes, however this process ends
            token = session.liveliness().declare_token(
                schema.key(f"{schema.ALIVE}/{ORCHESTRATOR}", prefix))
            stack.callback(token.undeclare)
            spec = resolve_can_spec(f"loopback:{hub_address}" if hub else spec, None)
            self.can_spec = spec
            self._record_can(spec)
            stack.callback(self._close_can_recording)
            self.say(f"zenoh router {endpoint}" + (" (an outside router, not the rig's own)"
                     if self.setup.router else " (multicast scouting off)")
                     + "".join(f", also listening on {e}" for e in self.setup.listen)
                     + (f"; key prefix {prefix}" if prefix != schema.PREFIX else "")
                     + f"; CAN bus: {spec}")
            live = self._write_live(endpoint)
            if live is not None:  # the run is ending: forcerig topics no longer finds it
                stack.callback(live.remove)
            self._write_metadata(recorder, spec, endpoint)
            # the per-step messages come in the nodes' log batches; the rest as sent
            self._record(session, recorder, [schema.key(k, prefix) for k in RECORDED])
            stack.callback(self._stop_recording_threads)
        # the recorder's priority is taken back here: the nodes start at normal priority
        # and ask for their own; what the recorder's threads hold is said with theirs
        stack.callback(session.declare_subscriber(f"{prefix}/event/*",
                                                  self._on_event).undeclare)
        # a closing node asks what is recorded of it, and waits for it (bus.runtime.node)
        stack.callback(session.declare_queryable(
            schema.key(schema.RECORDER_SEEN, prefix),
            lambda q: q.reply(q.key_expr, json.dumps(recorder.seen()),
                              encoding=JSON)).undeclare)
        stack.callback(session.liveliness().declare_subscriber(
            f"{prefix}/{schema.ALIVE}/*", self._on_alive, history=True).undeclare)
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
            f.write(self.scen.to_json())
        cfg_path = Path(f.name)
        stack.callback(cfg_path.unlink, missing_ok=True)
        # only once it holds the prefix (its token): a run refused because another rig
        # runs under it (setup.router) must not stop that rig's nodes. Pushed before the
        # children, so it runs after their clean-up would begin: it is what begins it.
        stopping = _StopAll(self, session, prefix)
        for name in NODES:
            if name not in self.setup.external:
                stack.enter_context(self._child(name, endpoint, cfg_path, spec, stopping))
        stack.callback(stopping)
        if self.setup.external:
            self._say_external(endpoint, spec)
        self._wait_ready()
        self._say_scheduling(recorder)
        peers = wait_peers(session, len(NODES), 3.0)
        self.say(f"all nodes ready ({peers} direct Zenoh links to the recorder): start")
        session.put(f"{prefix}/control", RunControl("start", time.monotonic_ns()).to_json(),
                    encoding=JSON)
        self._fail(self._supervise(recorder))

    # -- the resources of a run, each released by what took it ---------------------------
    @contextlib.contextmanager
    def _hosts_up(self) -> Iterator[None]:
        """The run's hosts and the kernel's netem on their links; removed at the end (a
        failure to remove them fails the run, naming what is left)."""
        assert self.net is not None
        try:
            self.net.up()
            for host, netem in self.setup.netem.items():
                self.net.netem(host, netem)
            self.say(self.net.describe())
            yield
        finally:
            try:
                self.net.down()
            except HostsError as exc:
                self._fail(str(exc))

    @contextlib.contextmanager
    def _recorder_priority_window(self) -> Iterator[str]:
        """This thread at the recorder's SCHED_FIFO priority while the session and the
        recording threads are made (they inherit it), taken back however the block ends."""
        granted = self._recorder_priority(True)
        try:
            yield granted
        finally:
            self._recorder_priority(False)

    @contextlib.contextmanager
    def _child(self, name: str, endpoint: str, cfg_path: Path, can_spec: str,
               stopping: _StopAll) -> Iterator[subprocess.Popen[bytes]]:
        """One node's process, spawned; at the end waited for until ``stopping``'s
        deadline (it was asked to stop), then its process group killed: nothing of it may
        survive the run."""
        self._spawn(name, endpoint, cfg_path, can_spec)
        p = self.children[name]
        try:
            yield p
        finally:
            stopping()  # a no-op when the run's stop has begun already
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.0, stopping.deadline - time.monotonic()))
            if p.poll() is None:
                self.say(f"{name} did not stop within {GRACE:g} s: killing it")
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)  # the group: nothing of it may survive
            p.wait()

    def _stop_recording_threads(self) -> None:
        """Let the last messages (Stats) reach the recorder, then stop its threads."""
        time.sleep(0.1)
        self._stop_recording.set()
        for t in self._threads:
            t.join(RECORDER_DRAIN_WAIT)

    def _close_can_recording(self) -> None:
        """The recorder's CAN bus, if its thread did not close it (it does, draining)."""
        if self._can_recording is not None:
            self._can_recording.close()

    def _close_log(self, recorder: Recorder) -> None:
        """The log's end: the failure, if any, then the file closed; in realtime, Foxglove's
        view added to the finished file."""
        if self.failure:
            recorder.metadata("failure", {"reason": self.failure})
        self._write_host(recorder)
        recorder.close()
        if not recorder.finished:
            return
        extra = {}
        if self.scen.run.clock == "realtime" and not self.failure:
            try:
                extra["timing"] = self._timing_record()
            except Exception as exc:  # the log is whole without it: say, do not fail
                self.say(f"the run's timing could not be judged ({type(exc).__name__}: "
                         f"{exc}); the log has no timing record")
        if self._view_after is not None or extra:
            try:
                n = add_view(self.out, self._view_after, extra)
                if self._view_after is not None:
                    self.say(f"Foxglove's view added to the log ({n} records)")
            except Exception as exc:  # the log is whole without it: say, do not fail
                self.say(f"Foxglove's view and the timing record could not be added "
                         f"({type(exc).__name__}: {exc}); the log is as recorded")

    def _timing_record(self) -> dict[str, str]:
        """The finished log's ``timing`` record: its timing quality and the theory at it
        (``rig.judging.timing``), each field as JSON; the header line says it in short."""
        from forcerig.rig.judging.results import to_builtins
        from forcerig.rig.judging.timing import judge, summary
        from forcerig.rig.metrics.analysis import ANALYSED, read_log

        t = judge(read_log(self.out, ANALYSED), self.scen)
        self.say(f"timing: {summary(t)}")
        return {k: json.dumps(v) for k, v in to_builtins(t).items()}

    def _write_metadata(self, recorder: Recorder, spec: str, endpoint: str) -> None:
        """The run's records (:func:`write_metadata`), with its router and its hosts."""
        write_metadata(recorder, self.scen, can=spec, prefix=self.prefix, zenoh=endpoint,
                       router="external" if self.setup.router else "spawned",
                       listen=self.setup.listen,
                       topology=self.net.topology() if self.net else {"kind": "loopback"})

    def _say_scheduling(self, recorder: Recorder) -> None:
        """The run's header line and the log's ``scheduling`` record: what each process
        was granted (realtime only: under lockstep nothing asks)."""
        with self._lock:
            for e in self.events:
                if e.kind == "scheduling":
                    self.scheduling[e.node] = e.detail
        if not self.scheduling:
            return
        order = [*NODES, "recorder", "bus"]
        got = {n: self.scheduling[n] for n in sorted(self.scheduling, key=lambda n: (
            order.index(n) if n in order else len(order), n))}
        self.say("scheduling: " + "; ".join(f"{n}: {t}" for n, t in got.items()))
        recorder.metadata("scheduling", got)
        kernel = machine.kernel_timing()  # what the kernel does to the loop's wake-ups
        if (kernel.preempt, kernel.cpuidle) not in _KERNEL_SAID:  # once: one kernel a command
            _KERNEL_SAID.add((kernel.preempt, kernel.cpuidle))
            for line in kernel.lines():
                self.say(f"kernel: {line}")
        recorder.metadata("kernel", {k: json.dumps(v) for k, v in
                                     dataclasses.asdict(kernel).items()})

    def _say_external(self, endpoint: str, spec: str) -> None:
        """How to start the nodes the run waits for (on another host: through the address
        the router was exposed on)."""
        there = self.setup.listen[0] if self.setup.listen else endpoint
        far = not is_loopback(endpoint_host_port(there)[0])
        self.say(f"waiting for external node(s) {', '.join(self.setup.external)}: start them "
                 f"with  forcerig node NAME --connect {there} --can {spec}"
                 + (" --allow-remote" if far else "")
                 + (f" --prefix {self.prefix}" if self.prefix != schema.PREFIX else "")
                 + f" --scenario {self.scen.run.id} (and this run's --set)")

    def _law_error(self, failure: str) -> str:
        """What the controller said when its law failed (its event, else its exit)."""
        said = [e.detail for e in self.events if e.kind == "law_error"]
        if said:
            return said[0]
        proc = self.children.get("controller")
        return failure if proc is not None and proc.poll() == LAW_EXIT else ""

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + READY_TIMEOUT
        while True:
            with self._lock:
                missing = [n for n in NODES if n not in self.alive]
            if self.can_hub and self.hub_clients < 3:  # recorder, sensor, controller
                missing.append(f"CAN hub clients ({self.hub_clients}/3)")
            if not missing:
                return
            dead = self._dead_child()
            if dead:
                raise ChildFailedError(f"before the start: {dead}")
            if time.monotonic() > deadline:
                raise RigTimeoutError(
                    f"not ready after {READY_TIMEOUT:g} s: {', '.join(missing)}")
            time.sleep(0.02)

    def _host_sample(self) -> machine.HostSample | None:
        """The machine and the CPU of the rig's processes now (realtime only)."""
        if self.scen.run.clock != "realtime":
            return None
        pids = [os.getpid(), *(p.pid for p in (*self.children.values(), self.hub,
                                              self.can_proc) if p is not None)]
        return machine.take_sample(pids)

    def _write_host(self, recorder: Recorder) -> None:
        """The log's ``host`` record: the machine over the run (realtime)."""
        if self.host is not None:
            window, rig = self.host
            recorder.metadata("host", {**window.to_dict(), "rig_cores": rig})

    def _supervise(self, recorder: Recorder) -> str:
        n = self.scen.n_steps
        bar = tqdm(total=n, unit="step", disable=not self.progress, file=self.log,
                   desc=f"{self.scen.run.id} {self.scen.run.clock}", mininterval=0.5,
                   dynamic_ncols=True)
        budget = (self.scen.run.duration * 5 if self.scen.run.clock == "realtime"
                  else self.scen.n_steps * 0.05) + 60.0
        deadline = time.monotonic() + budget
        done = 0
        first = last = self._host_sample()
        try:
            while True:
                dead = self._dead_child()
                if dead:
                    return dead
                if first is not None and time.monotonic() - last.at >= HOST_SAMPLE_PERIOD:
                    now = self._host_sample()
                    if now is not None and len(now.pid_cpu) == len(first.pid_cpu):
                        last = now  # every process of the rig is still there to be read
                        self.host = machine.measure(first, last) if last.at > first.at \
                            else None
                seen = min(recorder.state_count, n + 1)
                if seen > done:
                    bar.update(min(seen, n) - min(done, n))
                    done = seen
                running = [k for k, p in self.children.items() if p.poll() is None]
                with self._lock:
                    ext_alive = [e for e in self.setup.external if e in self.alive]
                if not running and not ext_alive:
                    return ""
                if "plant" not in running and "plant" not in ext_alive:
                    # the plant finished (or stopped at a limit): the others are told
                    # to stop once they answered what they had
                    time.sleep(0.2)
                    if self._session is not None:
                        self._session.put(f"{self.prefix}/control",
                                          RunControl("stop", time.monotonic_ns()).to_json(),
                                          encoding=JSON)
                    end = time.monotonic() + 5.0
                    while time.monotonic() < end and any(
                            p.poll() is None for p in self.children.values()):
                        time.sleep(0.02)
                    dead = self._dead_child()
                    return dead or ""
                if time.monotonic() > deadline:
                    return f"run did not finish within {budget:.0f} s (stuck at step {done})"
                time.sleep(0.02)
        finally:
            bar.close()


def result_summary(res: RunResult) -> str:
    """One paragraph about how the run ended."""
    counts = ", ".join(f"{k.split('/', 1)[-1]}={v}" for k, v in sorted(res.counts.items()))
    stops = [e for e in res.events if e.kind == "limit_stop"]
    head = (f"FAILED: {res.failure}" if not res.ok else
            f"stopped early by the plant's limits ({stops[0].detail})" if stops else
            "ran to its end")
    warn = [e for e in res.events if e.severity != "info"]
    lines = [f"{head}  ({res.wall_s:.1f} s wall; log {res.out})", f"  messages: {counts}"]
    if res.missing:
        lines.append("  LOST before the recorder (gaps in the senders' seq; the log says so "
                     "too): " + ", ".join(f"{k.split('/', 1)[-1]}={v}"
                                          for k, v in sorted(res.missing.items())))
    for e in warn[:10]:
        lines.append(f"  {e.severity} from {e.node} at step {e.step}: {e.kind}: {e.detail}")
    if len(warn) > 10:
        lines.append(f"  ... {len(warn) - 10} more warnings")
    return "\n".join(lines)


def dump_json(res: RunResult) -> str:
    """The result as JSON."""
    return json.dumps({"out": str(res.out), "ok": res.ok, "failure": res.failure,
                       "can": res.can_spec, "wall_s": res.wall_s, "counts": res.counts,
                       "missing": res.missing})
