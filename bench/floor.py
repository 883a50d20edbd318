"""The transport's floor: the rig's message pattern exchanged by bare Zenoh processes.

The rig (plant paced at 1 kHz, sensor, controller, recorder) spends CPU and loop time
both on its own work and in Zenoh. To tell the two apart, this benchmark runs the *same*
message pattern -- keys, payload sizes, SCHED_FIFO priorities, pacing, session set-up
(``bus.wire.session``) and router process (``bus.busproc``) -- in processes that do nothing
else. Measured in the same benchmark run as the rig, its figures are the floor that the
rig's CPU and loop timing are reported against, as ratios.

Per plant step k: plant -> ``state`` (420 B) + ``truth`` (380 B); the sensor answers each
truth with ``can/a`` + ``can/b`` (24 B); the controller answers each state with
``command`` (330 B), draining ``can/*`` on the way; the plant applies the newest command
and records the loop delay d = k - command step (nominal 1); a recorder gets everything.

Measurements: realtime (paced chain: CPU per process and per step, loop delay), loop
(paced plant + controller only), lockstep (the chain as fast as it goes), pingpong
(64-byte round trip). Children run as ``bench/floor.py --child ROLE`` in their own
sessions; every one is stopped by PID at the end, whatever happens.

``--work``: the same processes also do the rig's irreducible work per step, so that what
is left between the rig and this floor is the rig's own overhead, not physics, maths or
the recorder's inputs. It is the floor the rig's CPU is held against: the rig must stay
within 1.25x of it. Per step, on top of the messages:

- the plant: DART's ``world.step()`` of the PUMA 560 built as the rig's plant builds it
  (``plant.model.load_arm`` of ``plant/puma560.urdf`` into a world with gravity and the
  plant period as its time step, at the demo's q0), its joint forces set to the gravity
  load each step so that it stays put; the state carries its q and dq, the truth six
  numbers (the gravity load: a stand-in for the wrench, whose computation is the rig's);
- the controller: Pinocchio (``import pinocchio``, from the same URDF) on the received
  state's q: forward kinematics, the tool frame's placement and its frame Jacobian, and
  ``computeGeneralizedGravity``, which the command carries; the CAN payloads it drains are
  unpacked (``struct``);
- the sensor: noise on the truth's six numbers (a numpy Generator), quantised, and the
  ``struct.pack`` of its two 8-byte CAN payloads (FT_DATA_A, FT_DATA_B), one in each frame;
- every node sends a log batch every 10 ms on ``<prefix>/log/<role>``: the bytes it sent
  since the last batch, concatenated (the rig's batches, ``bus.wire.schema.pack_log``, add a
  small header a record); the recorder subscribes only to ``<prefix>/log/*`` and
  ``<prefix>/can/*`` (and the one ``quit``), as the rig's recorder takes log batches and
  CAN frames rather than every key, and drains them every 4 ms at normal priority, as
  the rig's does.

The JSON then says ``"work": true``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import itertools
import json
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from forcerig.bus.wire.session import PEER_LISTEN, open_session, wait_peers

ROOT = Path(__file__).resolve().parents[1]
HDR = struct.Struct("<q")  # step index at the start of every payload; shorter = quit
SIZE = {"state": 420, "truth": 380, "can": 24, "command": 330, "ping": 64}
TAIL = {k: bytes(n - HDR.size) for k, n in SIZE.items()}
# --work: what the payloads carry after the step index (then zeros to the same sizes)
STATE_W = struct.Struct("<q12d")  # step, q, dq
SIX_W = struct.Struct("<q6d")  # step, six numbers: the truth's (gravity load), the command's tau
CAN_A, CAN_B = struct.Struct("<4h"), struct.Struct("<2hBB")  # Fx Tx Fy Ty | Fz Tz status n
LOG_FLUSH = 0.01  # s between a node's log batches (bus.runtime.node.LOG_FLUSH)
DRAIN_PERIOD = 0.004  # s between the recorder's drains (rig.launch.orchestrator.DRAIN_PERIOD)
COUNTS = 100.0  # counts per N (and per N m) of the sensor's quantisation
NOISE = 0.05  # the sensor's noise, std, N (N m)
_RUNS = itertools.count()
Spec = tuple[str, int, Sequence[str]]  # role, SCHED_FIFO priority (0 = normal), extra args


def _realtime(prio: int) -> str:
    """1 us timer slack and (prio > 0) SCHED_FIFO, as the rig's nodes ask; what was granted."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK
    try:
        if prio > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return f"fifo{prio}" if prio > 0 else "normal"
    except OSError:  # PermissionError included
        return "normal(denied)"


def _pub(s: zenoh.Session, key: str) -> zenoh.Publisher:
    return s.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK,
                               reliability=zenoh.Reliability.RELIABLE)


def _sub(s: zenoh.Session, key: str) -> zenoh.Subscriber:
    return s.declare_subscriber(key, zenoh.handlers.FifoChannel(1024))


def _step(sample: zenoh.Sample) -> int | None:
    """Step index carried by a sample; None for a quit message."""
    pl = sample.payload.to_bytes()
    return HDR.unpack_from(pl)[0] if len(pl) >= HDR.size else None


def _say(word: str, obj: dict[str, Any]) -> None:
    print(word, json.dumps(obj), flush=True)


def _padded(body: bytes, kind: str) -> bytes:
    """``body`` (the step index first) with zeros to the payload size of ``kind``."""
    return body + bytes(SIZE[kind] - len(body))


class _Batch:
    """--work: a node's log batch, the bytes it sent, put on ``log/<role>`` every 10 ms."""

    def __init__(self, s: zenoh.Session, a: argparse.Namespace) -> None:
        self.pub = _pub(s, f"{a.prefix}/log/{a.child}")
        self.parts: list[bytes] = []
        self.at = time.monotonic()

    def add(self, *payloads: bytes) -> None:
        self.parts += payloads
        now = time.monotonic()
        if now - self.at >= LOG_FLUSH:
            self.at = now
            self.pub.put(b"".join(self.parts))
            self.parts.clear()


class _Arm:
    """--work: the plant's DART world, built as ``plant.node.Plant`` builds it."""

    def __init__(self, dt: float) -> None:
        import tomllib

        import dartpy as dart
        import numpy as np

        from forcerig.plant.model import load_arm

        self.world = dart.simulation.World()
        self.world.setTimeStep(dt)
        self.world.setGravity(np.array([0.0, 0.0, -9.81]))
        self.skel = load_arm(self.world).skeleton
        with (ROOT / "scenarios" / "demo.toml").open("rb") as f:
            self.skel.setPositions(np.asarray(tomllib.load(f)["plant"]["q0"], dtype=float))

    def step(self, k: int) -> tuple[bytes, bytes]:
        """The state and truth payloads of step ``k``, then one DART step held by gravity."""
        skel = self.skel
        g = skel.getGravityForces()
        state = _padded(STATE_W.pack(k, *skel.getPositions().tolist(),
                                     *skel.getVelocities().tolist()), "state")
        truth = _padded(SIX_W.pack(k, *g.tolist()), "truth")
        skel.setForces(g)
        self.world.step()
        return state, truth


class _Model:
    """--work: the controller's Pinocchio model of the same URDF, and its pass on a state."""

    def __init__(self) -> None:
        import numpy as np
        import pinocchio as pin

        from forcerig.plant.model import URDF_PATH

        self.pin, self.np = pin, np
        self.model = pin.buildModelFromUrdf(str(URDF_PATH))
        self.data = self.model.createData()
        self.tool = self.model.getFrameId("tool")

    def command(self, state: bytes) -> bytes:
        """The command for a state payload: FK, the tool's placement and Jacobian, gravity."""
        pin, m, d = self.pin, self.model, self.data
        k, *qdq = STATE_W.unpack_from(state)
        q = self.np.array(qdq[:6])
        pin.forwardKinematics(m, d, q)
        pin.updateFramePlacement(m, d, self.tool)
        pin.computeFrameJacobian(m, d, q, self.tool, pin.LOCAL_WORLD_ALIGNED)
        tau = pin.computeGeneralizedGravity(m, d, q)
        return _padded(SIX_W.pack(k, *tau.tolist()), "command")


class _Sensor:
    """--work: the sensor's noise on six numbers and its two CAN payloads."""

    def __init__(self) -> None:
        import numpy as np

        self.np, self.rng, self.n = np, np.random.default_rng(1), 0

    def frames(self, truth: bytes) -> tuple[bytes, bytes]:
        """The ``can/a`` and ``can/b`` payloads (step, then 8 data bytes) for a truth."""
        np = self.np
        k = HDR.unpack_from(truth)[0]
        w = np.frombuffer(truth, "<f8", 6, HDR.size) + self.rng.normal(0.0, NOISE, 6)
        tx, ty, tz, fx, fy, fz = np.clip(np.rint(w * COUNTS), -32768, 32767).astype(int).tolist()
        self.n = (self.n + 1) % 256
        head = HDR.pack(k)
        return (_padded(head + CAN_A.pack(fx, tx, fy, ty), "can"),
                _padded(head + CAN_B.pack(fz, tz, 0, self.n), "can"))


def _plant(s: zenoh.Session, a: argparse.Namespace) -> dict[str, Any]:
    """Paced plant (``--lockstep``: wait for command k before step k+1), see module doc."""
    st, cmd = _pub(s, f"{a.prefix}/state"), _sub(s, f"{a.prefix}/command")
    tr = None if a.no_truth else _pub(s, f"{a.prefix}/truth")
    arm, log = (_Arm(a.dt), _Batch(s, a)) if a.work else (None, None)
    _ready(s, a)
    sys.stdin.readline()  # "go"
    if a.lockstep:
        t0 = time.perf_counter()
        for k in range(a.steps):
            if arm is not None and log is not None:
                state, truth = arm.step(k)
                st.put(state)
                tr.put(truth)
                log.add(state, truth)
            else:
                st.put(HDR.pack(k) + TAIL["state"])
                tr.put(HDR.pack(k) + TAIL["truth"])
            end = time.monotonic() + 5.0
            while k == 0 and cmd.try_recv() is None:  # the first route may lag: never hang
                if time.monotonic() > end:
                    raise RuntimeError("no command for step 0")
                time.sleep(0.001)
            while k > 0 and _step(cmd.recv()) != k:
                pass
        el = time.perf_counter() - t0
        _say("RESULT", {"steps": a.steps, "seconds": el, "steps_per_s": a.steps / el})
        sys.stdin.readline()  # the parent reads CPU, then "stop"
        return {}
    marks: list[int] = []  # perf_counter_ns of the parent's "mark"s (the CPU window)
    stop = threading.Event()

    def control() -> None:
        for line in sys.stdin:
            if line.startswith("stop"):
                break
            marks.append(time.perf_counter_ns())
        stop.set()

    threading.Thread(target=control, daemon=True).start()
    dt_ns, delays, overruns, last, k = round(a.dt * 1e9), [], [], -1, 0
    t0 = time.perf_counter_ns()
    while not stop.is_set():
        deadline = t0 + k * dt_ns
        now = time.perf_counter_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
            now = time.perf_counter_ns()
        if now - deadline > dt_ns:
            overruns.append(k)
        while (smp := cmd.try_recv()) is not None:
            last = c if (c := _step(smp)) is not None else last
        delays.append(k - last if last >= 0 else -1)
        if arm is not None and log is not None:
            state, truth = arm.step(k)
            st.put(state)
            if tr is not None:
                tr.put(truth)
                log.add(state, truth)
            else:
                log.add(state)
        else:
            st.put(HDR.pack(k) + TAIL["state"])
            if tr is not None:
                tr.put(HDR.pack(k) + TAIL["truth"])
        k += 1
    s0, s1 = [min(k, max(0, -(-(m - t0) // dt_ns))) for m in marks[:2]] if len(marks) > 1 \
        else (0, k)  # first steps due at/after each mark
    win = sorted(d for d in delays[s0:s1] if d >= 0)
    n = len(win)
    return {"steps": s1 - s0, "total_steps": k, "overruns": sum(s0 <= o < s1 for o in overruns),
            "total_overruns": len(overruns), "hist": Counter(win),
            "at_one": win.count(1) / n if n else 0.0,
            "p99": win[min(n - 1, int(n * 0.99))] if n else None, "max": win[-1] if n else None}


def _sensor(s: zenoh.Session, a: argparse.Namespace) -> dict[str, Any]:
    """Answer each truth with two CAN-sized frames carrying its step."""
    truth = _sub(s, f"{a.prefix}/truth")
    ca, cb = _pub(s, f"{a.prefix}/can/a"), _pub(s, f"{a.prefix}/can/b")
    if a.work:
        model, log = _Sensor(), _Batch(s, a)
        _ready(s, a)
        n = 0
        while len(pl := truth.recv().payload.to_bytes()) >= HDR.size:
            fa, fb = model.frames(pl)
            ca.put(fa)
            cb.put(fb)
            log.add(fa, fb)
            n += 1
        return {"truths": n}
    _ready(s, a)
    n = 0
    while (k := _step(truth.recv())) is not None:
        ca.put(HDR.pack(k) + TAIL["can"])
        cb.put(HDR.pack(k) + TAIL["can"])
        n += 1
    return {"truths": n}


def _controller(s: zenoh.Session, a: argparse.Namespace) -> dict[str, Any]:
    """Answer each state with a command; drain CAN (paced) or wait for both of k (lockstep)."""
    state, cmd = _sub(s, f"{a.prefix}/state"), _pub(s, f"{a.prefix}/command")
    can = None if a.no_can else _sub(s, f"{a.prefix}/can/*")
    if a.work:
        return _controller_work(s, a, state, cmd, can)
    _ready(s, a)
    n = ncan = 0
    while (k := _step(state.recv())) is not None:
        got = 0
        while can is not None and a.lockstep and got < 2:
            if (c := _step(can.recv())) is None:
                return {"states": n, "can": ncan}
            got, ncan = got + (c == k), ncan + 1
        while can is not None and not a.lockstep and (smp := can.try_recv()) is not None:
            smp.payload.to_bytes()
            ncan += 1
        cmd.put(HDR.pack(k) + TAIL["command"])
        n += 1
    return {"states": n, "can": ncan}


def _controller_work(s: zenoh.Session, a: argparse.Namespace, state: zenoh.Subscriber,
                     cmd: zenoh.Publisher, can: zenoh.Subscriber | None) -> dict[str, Any]:
    """--work: :func:`_controller`, the CAN payloads unpacked and the command Pinocchio's."""
    model, log = _Model(), _Batch(s, a)
    _ready(s, a)
    n = ncan = 0

    def frame(smp: zenoh.Sample) -> int | None:
        """The step of a CAN payload, its 8 bytes unpacked by its frame (a or b)."""
        pl = smp.payload.to_bytes()
        if len(pl) < HDR.size:
            return None
        (CAN_B if str(smp.key_expr).endswith("/b") else CAN_A).unpack_from(pl, HDR.size)
        return HDR.unpack_from(pl)[0]

    while len(pl := state.recv().payload.to_bytes()) >= HDR.size:
        k, got = HDR.unpack_from(pl)[0], 0
        while can is not None and a.lockstep and got < 2:
            if (c := frame(can.recv())) is None:
                return {"states": n, "can": ncan}
            got, ncan = got + (c == k), ncan + 1
        while can is not None and not a.lockstep and (smp := can.try_recv()) is not None:
            frame(smp)
            ncan += 1
        out = model.command(pl)
        cmd.put(out)
        log.add(out)
        n += 1
    return {"states": n, "can": ncan}


def _recorder(s: zenoh.Session, a: argparse.Namespace) -> dict[str, Any]:
    """Receive everything under the prefix, count messages and bytes; stop on ``/quit``.

    --work: only the log batches and the CAN frames (and the quit), drained every DRAIN_PERIOD.
    """
    if a.work:
        subs = [s.declare_subscriber(f"{a.prefix}/{k}", zenoh.handlers.RingChannel(4096))
                for k in ("log/*", "can/*", "quit")]
        _ready(s, a)
        n = nbytes = 0
        while True:
            time.sleep(DRAIN_PERIOD)
            for sub in subs:
                while (smp := sub.try_recv()) is not None:
                    pl = smp.payload.to_bytes()
                    n, nbytes = n + 1, nbytes + len(pl)
                    if sub is subs[-1]:
                        return {"messages": n, "bytes": nbytes}
    sub = _sub(s, f"{a.prefix}/**")
    _ready(s, a)
    n = nbytes = 0
    while True:
        pl = (smp := sub.recv()).payload.to_bytes()
        n, nbytes = n + 1, nbytes + len(pl)
        if len(pl) < HDR.size and str(smp.key_expr).endswith("/quit"):
            return {"messages": n, "bytes": nbytes}


def _echo(s: zenoh.Session, a: argparse.Namespace) -> dict[str, Any]:
    """Echo each ping on pong, blocking in recv."""
    ping, pong = _sub(s, f"{a.prefix}/ping"), _pub(s, f"{a.prefix}/pong")
    _ready(s, a)
    n = 0
    while len(pl := ping.recv().payload.to_bytes()) >= HDR.size:
        pong.put(pl)
        n += 1
    return {"echoed": n}


def _pinger(s: zenoh.Session, a: argparse.Namespace) -> dict[str, Any]:
    """Time ``--steps`` round trips of 64 bytes, 0.5 ms apart; then quit the echo."""
    ping, pong = _pub(s, f"{a.prefix}/ping"), _sub(s, f"{a.prefix}/pong")
    _ready(s, a)
    sys.stdin.readline()
    msg = HDR.pack(0) + TAIL["ping"]
    for _ in range(500):  # handshake: the first route may lag, never block on it
        ping.put(msg)
        time.sleep(0.01)
        if pong.try_recv() is not None:
            break
    time.sleep(0.05)
    while pong.try_recv() is not None:
        pass
    rtt = []
    for _ in range(a.steps):
        t0 = time.perf_counter_ns()
        ping.put(msg)
        pong.recv()
        rtt.append((time.perf_counter_ns() - t0) / 1e3)
        time.sleep(0.0005)
    ping.put(b"quit")
    return {"rtt_us": sorted(rtt)}


def _ready(s: zenoh.Session, a: argparse.Namespace) -> None:
    """Wait for the direct links to the other peers (peer mode), then say READY."""
    _say("READY", {"peers": wait_peers(s, a.peers, 10.0) if a.mode == "peer" else 0,
                   "sched": a.sched})


ROLES = {f.__name__[1:]: f for f in (_plant, _sensor, _controller, _recorder, _echo, _pinger)}


class _Child:
    """A child process in its own session; its stdout lines pumped into a queue."""

    def __init__(self, role: str, argv: Sequence[str]) -> None:
        self.role, self.lines = role, queue.Queue[str | None]()
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, start_new_session=True, cwd=ROOT)
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def expect(self, word: str, timeout: float = 10.0) -> Any:
        """The JSON (or text) after the next stdout line that starts with ``word``."""
        end = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(f"{self.role}: no {word} within {timeout} s") from None
            if line is None:
                raise RuntimeError(f"{self.role} exited ({self.proc.wait()}) before {word}")
            if line.startswith(word):
                rest = line[len(word):].strip()
                return json.loads(rest) if rest.startswith("{") else rest

    def send(self, line: str) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.proc.stdin.write(line + "\n")  # type: ignore[union-attr]
            self.proc.stdin.flush()  # type: ignore[union-attr]

    def cpu(self) -> float:
        """user + sys CPU seconds of all its threads so far (/proc/PID/stat utime + stime)."""
        with open(f"/proc/{self.proc.pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Rig:
    """Router + children + the parent's client session (for quit messages), as a context.

    Leaving it (also on an exception or KeyboardInterrupt) closes every child's stdin,
    gives it 2 s to exit, then SIGINT to its group by PID, SIGKILL 3 s later, and reaps.
    """

    def __init__(self, specs: Sequence[Spec], mode: str, router_prio: int) -> None:
        self.specs, self.mode, self.router_prio = specs, mode, max(router_prio, 0)
        self.prefix = f"floor{os.getpid()}_{next(_RUNS)}"
        self.kids: dict[str, _Child] = {}
        self.ctl: zenoh.Session | None = None

    def __enter__(self) -> _Rig:
        try:
            self.kids["router"] = _Child("router", [sys.executable, "-m",
                                                    "forcerig.bus.busproc", "--port",
                                                    "0", "--priority", str(self.router_prio)])
            ep = self.kids["router"].expect("ZENOH", 15.0)
            self.ctl = open_session(ep, mode="client")
            for role, prio, extra in self.specs:
                self.kids[role] = _Child(role, [
                    sys.executable, __file__, "--child", role, "--endpoint", ep, "--mode",
                    self.mode, "--prefix", self.prefix, "--prio", str(prio),
                    "--peers", str(len(self.specs) - 1), *extra])
            self.ready = {role: self.kids[role].expect("READY", 30.0) for role, _, _ in self.specs}
            time.sleep(0.5)  # let every subscription reach its publishers
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.ctl is not None:
            self.ctl.close()
        kids = list(self.kids.values())
        for c in kids:
            with contextlib.suppress(OSError, ValueError):
                c.proc.stdin.close()  # type: ignore[union-attr]
        for grace, sig in ((2.0, signal.SIGINT), (3.0, signal.SIGKILL), (None, None)):
            end = time.monotonic() + (grace or 0)
            for c in kids:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    c.proc.wait(None if grace is None else max(0.0, end - time.monotonic()))
                if sig is not None and c.proc.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(c.proc.pid, sig)

    def cpu(self) -> dict[str, float]:
        return {role: c.cpu() for role, c in self.kids.items()}

    def quit(self, *keys: str) -> None:
        for key in keys:
            self.ctl.put(f"{self.prefix}/{key}", b"quit",  # type: ignore[union-attr]
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def results(self, *roles: str) -> dict[str, Any]:
        return {r: self.kids[r].expect("RESULT") for r in roles}


def _cpu(c0: dict[str, float], c1: dict[str, float], window: float, steps: int) -> dict[str, Any]:
    """Cores per process and in total over the window; CPU us per plant step."""
    us = {r: (c1[r] - c0[r]) / max(steps, 1) * 1e6 for r in c0}
    per = {r: (c1[r] - c0[r]) / window for r in c0}
    return {"cores_total": sum(per.values()), "per_process": per, "us_per_step": us,
            "us_per_step_total": sum(us.values()), "window_s": window}


def _worked(specs: list[Spec], work: bool) -> list[Spec]:
    """``specs`` with ``--work`` given to every child when ``work``."""
    return [(r, p, [*x, "--work"]) for r, p, x in specs] if work else specs


def _paced(specs: list[Spec], quits: Sequence[str], seconds: float, mode: str,
           rt_priority: int, warmup: float) -> dict[str, Any]:
    with _Rig(specs, mode, rt_priority - 2 if rt_priority > 0 else 0) as rig:
        plant = rig.kids["plant"]
        plant.send("go")
        time.sleep(warmup)
        plant.send("mark")
        c0, t0 = rig.cpu(), time.monotonic()
        time.sleep(seconds)
        plant.send("mark")
        c1, window = rig.cpu(), time.monotonic() - t0
        plant.send("stop")
        res = plant.expect("RESULT")
        rig.quit(*quits)
        others = rig.results(*(r for r, _, _ in specs if r != "plant"))
    out = _cpu(c0, c1, window, res["steps"])
    out.update({k: res[k] for k in ("steps", "overruns", "at_one", "p99", "max")},
               loop_delay_hist={int(d): n for d, n in sorted(res["hist"].items(),
                                                             key=lambda x: int(x[0]))},
               peers={r: v["peers"] for r, v in rig.ready.items()},
               sched={r: v["sched"] for r, v in rig.ready.items()})
    if "recorder" in others:
        out["recorded"] = others["recorder"]["messages"]
        out["recorded_bytes"] = others["recorder"]["bytes"]
    return out


def realtime_floor(seconds: float = 10.0, dt: float = 0.001, mode: str = "peer",
                   rt_priority: int = 50, warmup: float = 2.0,
                   work: bool = False) -> dict[str, Any]:
    """Paced plant + sensor + controller + recorder: CPU over a steady window, loop delay.
    ``work``: each does the rig's irreducible work too (module doc, ``--work``)."""
    side = max(rt_priority - 5, 1) if rt_priority > 0 else 0
    specs = [("recorder", 0, []), ("sensor", side, []), ("controller", side, []),
             ("plant", rt_priority, ["--dt", str(dt)])]
    out = _paced(_worked(specs, work), ("truth", "state", "quit"), seconds, mode, rt_priority,
                 warmup)
    return {**out, "work": work}


def two_process_loop(seconds: float = 10.0, dt: float = 0.001, mode: str = "peer",
                     rt_priority: int = 50, warmup: float = 2.0,
                     work: bool = False) -> dict[str, Any]:
    """Paced plant (state only) and a controller answering each state: the bare loop."""
    side = max(rt_priority - 5, 1) if rt_priority > 0 else 0
    specs = [("controller", side, ["--no-can"]),
             ("plant", rt_priority, ["--dt", str(dt), "--no-truth"])]
    return {**_paced(_worked(specs, work), ("state",), seconds, mode, rt_priority, warmup),
            "work": work}


def lockstep_floor(steps: int = 5000, mode: str = "peer", work: bool = False) -> dict[str, Any]:
    """The whole chain in lockstep, as fast as it goes: steps/s and CPU; no SCHED_FIFO."""
    specs = _worked([("recorder", 0, []), ("sensor", 0, []), ("controller", 0, ["--lockstep"]),
                     ("plant", 0, ["--lockstep", "--steps", str(steps)])], work)
    with _Rig(specs, mode, 0) as rig:
        plant = rig.kids["plant"]
        plant.send("go")
        c0, t0 = rig.cpu(), time.monotonic()
        res = plant.expect("RESULT", 30.0 + steps * 0.02)
        c1, window = rig.cpu(), time.monotonic() - t0
        plant.send("stop")
        rig.quit("truth", "state", "quit")
        rec = rig.results("sensor", "controller", "recorder")["recorder"]
    fig = _cpu(c0, c1, window, steps)
    return {"steps_per_s": res["steps_per_s"], "cores_total": fig["cores_total"],
            "per_process": fig["per_process"], "us_per_step": fig["us_per_step"],
            "recorded": rec["messages"], "peers": {r: v["peers"] for r, v in rig.ready.items()},
            "work": work}


def ping_pong(n: int = 2000, mode: str = "peer") -> dict[str, Any]:
    """Round trip of 64 bytes between two processes (the echo blocks in recv), in us."""
    with _Rig([("echo", 0, []), ("pinger", 0, ["--steps", str(n)])], mode, 0) as rig:
        rig.kids["pinger"].send("go")
        rtt = rig.kids["pinger"].expect("RESULT", 30.0 + n * 0.01)["rtt_us"]
        rig.results("echo")
    return {"p50_us": rtt[len(rtt) // 2], "p99_us": rtt[min(len(rtt) - 1, int(len(rtt) * 0.99))],
            "max_us": rtt[-1], "rtt_us": rtt, "peers": rig.ready["pinger"]["peers"]}


def _print_paced(name: str, r: dict[str, Any]) -> None:
    for role, cores in r["per_process"].items():
        print(f"{name:8} {role:10} {cores:6.3f} cores {r['us_per_step'][role]:7.1f} us/step")
    print(f"{name:8} {'total':10} {r['cores_total']:6.3f} cores {r['us_per_step_total']:7.1f} "
          f"us/step  steps {r['steps']}  overruns {r['overruns']}")
    h = list(r["loop_delay_hist"].items())
    tail = f" +{sum(n for _, n in h[6:])} at >{h[5][0]}" if len(h) > 6 else ""
    print(f"{name:8} loop delay {dict(h[:6])}{tail}  at one {100 * r['at_one']:.2f} %  "
          f"p99 {r['p99']}  max {r['max']}  peers {r['peers']}  sched {r['sched']}")


def main(argv: list[str] | None = None) -> int:
    """CLI: run the floor measurements and print them (or run one child role)."""
    p = argparse.ArgumentParser(prog="bench/floor.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0, help="steady-state window, s")
    p.add_argument("--warmup", type=float, default=2.0, help="paced run before the window, s")
    p.add_argument("--dt", type=float, default=0.001, help="plant period, s")
    p.add_argument("--mode", choices=("peer", "client"), default="peer",
                   help="peer: direct links, router only a rendezvous; client: all via router")
    p.add_argument("--rt-priority", type=int, default=50,
                   help="plant SCHED_FIFO priority; sensor/controller -5, router -2; 0 = none")
    p.add_argument("--lockstep-steps", type=int, default=5000)
    p.add_argument("--pings", type=int, default=2000, help="ping-pong round trips")
    p.add_argument("--only", choices=("realtime", "loop", "lockstep", "pingpong"))
    p.add_argument("--work", action="store_true",
                   help="the processes do the rig's irreducible work per step too (DART's "
                   "step, Pinocchio's pass, the sensor's noise and frames, log batches to a "
                   "recorder of log batches and CAN): the floor the rig is held to 1.25x of")
    p.add_argument("--child", choices=sorted(ROLES), help=argparse.SUPPRESS)
    for opt in ("--endpoint", "--prefix"):
        p.add_argument(opt, help=argparse.SUPPRESS)
    for opt in ("--prio", "--peers", "--steps"):
        p.add_argument(opt, type=int, default=0, help=argparse.SUPPRESS)
    for opt in ("--lockstep", "--no-truth", "--no-can"):
        p.add_argument(opt, action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        a.sched = _realtime(a.prio)  # before the session: Zenoh's threads inherit it
        s = open_session(a.endpoint, mode=a.mode, listen=PEER_LISTEN)
        try:
            if res := ROLES[a.child](s, a):
                _say("RESULT", res)
        finally:
            s.close()
        return 0
    out: dict[str, Any] = {"mode": a.mode, "dt": a.dt, "rt_priority": a.rt_priority}
    if a.work:
        out["work"] = True
        print("with the rig's irreducible work per step (--work): DART's step, Pinocchio's "
              "pass, the sensor's noise and frames, log batches", flush=True)
    if a.only in (None, "realtime"):
        out["realtime"] = realtime_floor(a.seconds, a.dt, a.mode, a.rt_priority, a.warmup,
                                         a.work)
        _print_paced("realtime", out["realtime"])
        print(f"realtime recorded {out['realtime']['recorded']} messages"
              + (f", {out['realtime']['recorded_bytes']} B (log batches and CAN)"
                 if a.work else ""))
    if a.only in (None, "loop"):
        out["loop"] = two_process_loop(a.seconds, a.dt, a.mode, a.rt_priority, a.warmup,
                                       a.work)
        _print_paced("loop", out["loop"])
    if a.only in (None, "lockstep"):
        r = out["lockstep"] = lockstep_floor(a.lockstep_steps, a.mode, a.work)
        per = "  ".join(f"{k} {v:.3f}" for k, v in r["per_process"].items())
        print(f"lockstep {r['steps_per_s']:.0f} steps/s  {r['cores_total']:.3f} cores ({per})")
    if a.only in (None, "pingpong"):
        r = out["pingpong"] = ping_pong(a.pings, a.mode)
        print(f"pingpong p50 {r['p50_us']:.1f} us  p99 {r['p99_us']:.1f} us  "
              f"max {r['max_us']:.1f} us  peers {r['peers']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
