"""A running rig seen from the shell: its state file, its topics listed and echoed.

``forcerig topics`` and ``forcerig echo TOPIC`` are for a live rig what ``ros2 topic
list/echo`` and ``z_sub`` are for theirs. They find the rig by its router (``--port``,
``--connect``) or by the small state file each run's orchestrator keeps while it runs,
``runs/.live/<pid>-<n>.json`` (router endpoint, prefix, scenario, clock, log, PID): it is
removed when the run ends, however it ends but by SIGKILL, and a file whose PID is gone
(or is another process now) is ignored and removed.

Both open a Zenoh *client* session to the rig's router -- not a peer one: a peer would
link directly to the nodes and count among the peers they wait for at start-up -- and
take what they subscribe to into a ``RingChannel``, filled by Zenoh's own threads: a
reader whose Python falls behind (a terminal, a pipe nobody reads) loses the oldest
samples on its own side instead of filling its link, which would block the rig's
publishers (reliable, BLOCK). What they do cost the rig is one more copy of each sample
asked for, sent by the node to the router.

Log batches (``<prefix>/log/<node>``, ``bus.wire.schema.pack_log``) are decoded into the
messages they carry: ``topics`` counts those messages under their own keys, and
``echo`` prints each logged message once -- from the wire where it also travels on its
own (``plant/state``...), from the batches where it travels only there
(``sensor/sample``), and every record of a batch when a log key itself is asked for
(``echo log/plant``).
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import msgspec
import zenoh

from forcerig.bus.wire import schema
from forcerig.bus.wire.session import check_endpoint, open_session
from forcerig.errors import BusError, ConfigError, ProtocolError, RigError

LIVE_DIR = Path("runs") / ".live"  # relative to where the rig was started
QUEUE = 1 << 14  # samples a reader holds before it drops the oldest (its side only)
POLL = 0.005  # s between drains of what has arrived
LOOK = 1.0  # s echo watches what the rig publishes, to say a key nobody publishes on
_FILES = itertools.count()  # several orchestrators in one process: one file each


def _proc_start(pid: int) -> str:
    """When process ``pid`` started (clock ticks since boot, /proc), "" if unknown: a PID
    reused by another process has another start."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


def _alive(pid: int, start: str) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive, and not ours to check
        return True
    return not start or _proc_start(pid) in ("", start)


@dataclass(frozen=True)
class LiveRig:
    """What a running rig's state file says about it."""

    pid: int
    endpoint: str  # the router its nodes use (tcp/127.0.0.1:PORT, or --router's)
    prefix: str
    scenario: str
    clock: str
    log: str
    listen: tuple[str, ...] = ()  # where else the rig's own router listens (--listen)
    router: str = "spawned"  # spawned (by the run) or external (--router)
    started_unix_ns: int = 0
    proc_start: str = ""
    path: Path | None = field(default=None, compare=False)

    def describe(self) -> str:
        """One line: prefix, router, scenario, clock, PID, log."""
        return (f"rig {self.prefix!r} at {self.endpoint} ({self.scenario}, {self.clock}, "
                f"pid {self.pid}; log {self.log})")


class LiveFile:
    """The state file of one run, written at its start and removed at its end."""

    def __init__(self, rig: LiveRig, directory: Path = LIVE_DIR) -> None:
        self.path = directory / f"{rig.pid}-{next(_FILES)}.json"
        body = {k: v for k, v in rig.__dict__.items() if k != "path"}
        directory.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(body, indent=1) + "\n")
        tmp.replace(self.path)  # a reader never sees half a file

    def remove(self) -> None:
        """Remove the file (the run is over); nothing if it is already gone."""
        self.path.unlink(missing_ok=True)


def write_live(**info: Any) -> LiveFile:
    """Write this process's state file for a run (``LiveRig``'s fields but ``pid``)."""
    directory = Path(info.pop("directory", LIVE_DIR))
    pid = os.getpid()
    return LiveFile(LiveRig(pid=pid, proc_start=_proc_start(pid), **info), directory)


def live_rigs(directory: Path = LIVE_DIR) -> list[LiveRig]:
    """The rigs running now, by their state files, oldest first; stale files removed."""
    out = []
    for path in sorted(directory.glob("*.json")) if directory.is_dir() else []:
        try:
            body = json.loads(path.read_text())
            rig = LiveRig(**{**body, "listen": tuple(body.get("listen", ()))}, path=path)
        except (OSError, ValueError, TypeError):
            continue  # being written, or not ours
        if _alive(rig.pid, rig.proc_start):
            out.append(rig)
        else:
            path.unlink(missing_ok=True)
    return sorted(out, key=lambda r: r.started_unix_ns)


def find_rig(*, port: int | None = None, connect: str | None = None,
             prefix: str | None = None, pid: int | None = None, allow_remote: bool = False,
             directory: Path = LIVE_DIR) -> tuple[str, str, LiveRig | None]:
    """The router endpoint and key prefix of the rig to look at, and its state file.

    By ``--connect`` or ``--port`` (the prefix from ``--prefix``, or from the one state
    file of that router, or the default); otherwise the one rig whose state file is in
    ``directory`` (narrowed by ``--prefix`` and ``--pid``). Several or none is a RigError
    that lists what there is and says how to choose.
    """
    if prefix is not None:
        schema.check_prefix(prefix)
    rigs = live_rigs(directory)
    if connect is not None or port is not None:
        endpoint = (check_endpoint(connect, allow_remote=allow_remote) if connect is not None
                    else f"tcp/127.0.0.1:{port}")
        here = [r for r in rigs if endpoint in (r.endpoint, *r.listen)
                and (prefix is None or r.prefix == prefix)]
        if prefix is None and len({r.prefix for r in here}) > 1:
            raise RigError(f"several rigs share the router {endpoint}: choose one with "
                           "option.prefix\n" + "\n".join("  " + r.describe() for r in here))
        chosen = here[0] if len(here) == 1 else None
        return endpoint, prefix or (here[0].prefix if here else schema.PREFIX), chosen
    cands = [r for r in rigs if (prefix is None or r.prefix == prefix)
             and (pid is None or r.pid == pid)]
    if not cands:
        known = "".join("\n  " + r.describe() for r in rigs)
        raise RigError(f"no running rig found in {directory}/"
                       + (f" matching {'option.prefix ' + prefix if prefix else ''}"
                          f"{' option.pid ' + str(pid) if pid else ''}; running:{known}" if rigs
                          else "") + " (start one with forcerig run or demo from this folder, "
                       "or give its router with option.port PORT or option.connect tcp/HOST:PORT)")
    if len(cands) > 1:
        raise RigError("several rigs are running: choose one with option.prefix NAME, "
                       "option.pid PID or option.port PORT\n"
                       + "\n".join("  " + r.describe() for r in cands))
    return cands[0].endpoint, cands[0].prefix, cands[0]


def connect_reader(endpoint: str) -> zenoh.Session:
    """A client session to a rig's router (a BusError that says so if nothing is there)."""
    try:
        return open_session(endpoint, mode="client")
    except BusError as exc:
        raise BusError(f"{exc} (is a rig running with its router there?)") from None


# -- topics -------------------------------------------------------------------------------

@dataclass
class Seen:
    """One key seen on a live rig, and how often."""

    key: str
    count: int = 0
    encoding: str = ""
    via: str = ""  # the log keys it arrived in (a message logged only in batches)

    def type_name(self, prefix: str) -> str:
        """The schema type of the key (bus.wire.schema), ``forcerig.LogBatch``, or ``?``."""
        if self.key.startswith(f"{prefix}/{schema.LOG}/"):
            return "forcerig.LogBatch"
        try:
            return schema.type_for_key(self.key, prefix).TYPE
        except ProtocolError:
            return "?"


def _drain(sub: zenoh.Subscriber) -> Iterator[zenoh.Sample]:
    while (sample := sub.try_recv()) is not None:
        yield sample


def watch_topics(session: zenoh.Session, prefix: str, seconds: float
                 ) -> tuple[dict[str, Seen], list[str]]:
    """Every key under ``prefix`` seen for ``seconds`` s, with the messages its log batches
    carried counted under their own keys; and the names of the liveliness tokens there
    (the nodes and orchestrator that are up)."""
    seen: dict[str, Seen] = {}
    log_head = f"{prefix}/{schema.LOG}/"
    alive = sorted(str(r.ok.key_expr).rsplit("/", 1)[-1]
                   for r in session.liveliness().get(f"{prefix}/{schema.ALIVE}/*", timeout=1.0)
                   if r.ok is not None)
    sub = session.declare_subscriber(f"{prefix}/**", zenoh.handlers.RingChannel(QUEUE))
    try:
        # timed from the first sample: the subscription takes a moment to reach the nodes
        end = time.monotonic() + seconds + 1.0
        first = True
        while time.monotonic() < end:
            for sample in _drain(sub):
                if first:
                    end, first = time.monotonic() + seconds, False
                k = str(sample.key_expr)
                s = seen.setdefault(k, Seen(k))
                s.count += 1
                s.encoding = str(sample.encoding)
                if k.startswith(log_head):
                    try:
                        records = schema.unpack_log(sample.payload.to_bytes())
                    except ProtocolError:
                        continue
                    for topic, _ in records:
                        if topic in schema.LOG_ONLY:
                            r = seen.setdefault(f"{prefix}/{topic}", Seen(f"{prefix}/{topic}"))
                            r.count += 1
                            if k not in r.via.split(", "):
                                r.via = ", ".join(filter(None, [r.via, k]))
            time.sleep(POLL)
    finally:
        sub.undeclare()
    return seen, alive


def format_topics(seen: dict[str, Seen], alive: list[str], prefix: str, seconds: float,
                  where: str) -> str:
    """The ``forcerig topics`` table: key, rate, type, encoding (or the batches it is in)."""
    lines = [where, "alive: " + (", ".join(alive) or "nothing (no node or orchestrator token)"),
             f"seen in {seconds:g} s:" if seen else f"nothing published under {prefix}/ in "
             f"{seconds:g} s"]
    if seen:
        width = max(len(k) for k in seen) + 2
        lines.append(f"  {'key':{width}s}{'rate/s':>9s}  {'type':24s}encoding")
        for k, s in sorted(seen.items()):
            how = f"(in log batches: {s.via})" if s.via else s.encoding
            lines.append(f"  {k:{width}s}{s.count / seconds:9.1f}  {s.type_name(prefix):24s}"
                         f"{how}")
    return "\n".join(lines)


def topics_json(seen: dict[str, Seen], alive: list[str], prefix: str, seconds: float,
                rig: LiveRig | None, endpoint: str) -> dict[str, Any]:
    """The ``forcerig topics --json`` object."""
    return {"endpoint": endpoint, "prefix": prefix, "seconds": seconds, "alive": alive,
            "pid": rig.pid if rig else None, "scenario": rig.scenario if rig else None,
            "topics": [{"key": k, "count": s.count, "rate_hz": s.count / seconds,
                        "type": s.type_name(prefix), "encoding": s.encoding,
                        "in_log_batches": s.via.split(", ") if s.via else []}
                       for k, s in sorted(seen.items())]}


# -- echo ---------------------------------------------------------------------------------

def topic_key(prefix: str, topic: str) -> str:
    """The key expression of ``topic``: relative to the prefix (``plant/state``,
    ``event/*``, ``**``) or already under it (``rig-a/plant/state``); ConfigError if it is
    no key expression."""
    key = topic if topic.startswith(f"{prefix}/") else schema.key(topic.strip("/"), prefix)
    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError as exc:
        why = str(exc).split(" at /", 1)[0]  # not the Rust source's path
        raise ConfigError(f"TOPIC {topic!r}: not a Zenoh key expression ({why}); "
                          "e.g. plant/state, event/*, log/plant, '**'") from None
    return key


class _Echo:
    """Which messages ``echo`` prints, and how (see the module's doc)."""

    def __init__(self, prefix: str, key: str, with_key: bool, out: TextIO, err: TextIO,
                 count: int = 0) -> None:
        self.prefix = prefix
        self.count = count  # print no more than this (0: no end)
        self.ke = zenoh.KeyExpr(key)
        self.with_key = with_key
        self.out, self.err = out, err
        self.log_head = f"{prefix}/{schema.LOG}/"
        self._mine: dict[str, bool] = {}
        self._warned: set[str] = set()
        self.printed = 0
        #: the key asks for a message that travels in log batches only (sensor/sample)
        self.log_only = any(self.matches(schema.key(t, prefix)) for t in schema.LOG_ONLY)

    def matches(self, key: str) -> bool:
        hit = self._mine.get(key)
        if hit is None:
            hit = self._mine[key] = self.ke.intersects(zenoh.KeyExpr(key))
        return hit

    def sample(self, sample: zenoh.Sample, batches_here: bool) -> None:
        """Print what ``sample`` holds that was asked for; log batches only where
        ``batches_here`` (one subscription takes them, never two)."""
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if not key.startswith(self.log_head):
            self.emit(key, payload)
            return
        if not batches_here:
            return
        try:
            records = schema.unpack_log(payload)
        except ProtocolError as exc:
            print(f"[echo] {key}: {exc}", file=self.err, flush=True)
            return
        asked = self.matches(key)  # a log key itself was asked for: all its records
        for topic, data in records:
            rk = schema.key(topic, self.prefix)
            mine = self.matches(rk)
            if (mine and topic in schema.LOG_ONLY) or (asked and not mine):
                self.emit(rk, data, via=key)

    @property
    def done(self) -> bool:
        """``count`` messages are printed."""
        return 0 < self.count <= self.printed

    def emit(self, key: str, payload: bytes, via: str = "") -> None:
        """One JSON line: the message as sent, or with ``--with-key`` ``{"key", "msg"}``."""
        if self.done:  # a batch carries several
            return
        try:
            msgspec.json.decode(payload)
        except msgspec.DecodeError:
            print(f"[echo] {key}: not JSON ({len(payload)} bytes), skipped", file=self.err,
                  flush=True)
            return
        if key not in self._warned:
            try:
                schema.type_for_key(key, self.prefix).from_json(payload)
            except ProtocolError as exc:  # said once a key; the message is printed anyway
                self._warned.add(key)
                print(f"[echo] {key}: {exc}", file=self.err, flush=True)
        text = payload.decode()
        if self.with_key:
            text = (f'{{"key":{json.dumps(key)},' + (f'"via":{json.dumps(via)},' if via else "")
                    + f'"msg":{text}}}')
        self.out.write(text + "\n")
        self.out.flush()
        self.printed += 1


def _still_there(session: zenoh.Session, token: str) -> bool:
    """The liveliness ``token`` is up, asked again a moment after it went: a reader
    suspended longer than Zenoh's lease (10 s) is dropped by the router, and sees every
    token go -- and come back once it has reconnected."""
    time.sleep(0.5)
    return any(r.ok is not None for r in session.liveliness().get(token, timeout=2.0))


def echo(session: zenoh.Session, prefix: str, topic: str, *, count: int = 0,
         with_key: bool = False, timeout: float = 0.0, out: TextIO = sys.stdout,
         err: TextIO = sys.stderr) -> tuple[str, bool]:
    """Print every message on ``topic`` of the rig under ``prefix`` as a JSON line, until
    ``count`` are printed (0: no end), ``timeout`` seconds have passed (0: none), Ctrl-C,
    or the rig's orchestrator goes away. Returns why it ended, and whether it got what it
    asked for (``count`` messages, or any at all without a count) when the timeout ended it.

    A key on which nothing comes in the first :data:`LOOK` seconds while the rig publishes
    on others is said at once, with the keys the rig has, as ``ros2 topic echo`` warns of
    a topic not published yet; it keeps waiting (the key may come later).
    """
    key = topic_key(prefix, topic)
    ech = _Echo(prefix, key, with_key, out, err, count)
    subs = [session.declare_subscriber(key, zenoh.handlers.RingChannel(QUEUE))]
    log_ke = f"{prefix}/{schema.LOG}/*"
    if ech.log_only:  # the batches, for the messages only they carry
        subs.append(session.declare_subscriber(log_ke, zenoh.handlers.RingChannel(QUEUE)))
    # what the rig publishes, for a moment: to say at once that the key is none of it
    look: zenoh.Subscriber | None = session.declare_subscriber(
        f"{prefix}/**", zenoh.handlers.RingChannel(QUEUE))
    seen: set[str] = set()
    orch = session.liveliness().declare_subscriber(
        f"{prefix}/{schema.ALIVE}/orchestrator", zenoh.handlers.RingChannel(16), history=True)
    had_rig = False
    t0 = time.monotonic()
    try:
        while True:
            for i, sub in enumerate(subs):
                for sample in _drain(sub):
                    ech.sample(sample, batches_here=i == len(subs) - 1)
                    if ech.done:
                        return f"{ech.printed} messages", True
            for tok in _drain(orch):
                if tok.kind == zenoh.SampleKind.PUT:
                    had_rig = True
                elif had_rig and not _still_there(session, str(tok.key_expr)):
                    return f"the rig ended ({ech.printed} messages)", ech.printed > 0
            now = time.monotonic() - t0
            if look is not None:
                seen.update(str(smp.key_expr) for smp in _drain(look))
                if now >= LOOK:
                    look.undeclare()
                    look = None
                    if not ech.printed and not ech.log_only and seen and not any(
                            ech.matches(k) for k in seen):
                        rel = sorted({k.removeprefix(f"{prefix}/") for k in seen})
                        print(f"[echo] nothing is published on {key} (in {LOOK:g} s the rig "
                              f"published on: {', '.join(rel)}); still waiting",
                              file=err, flush=True)
            if 0 < timeout <= now:
                return (f"--timeout {timeout:g} s ({ech.printed} messages)",
                        ech.printed >= max(count, 1))
            time.sleep(POLL)
    except KeyboardInterrupt:
        return f"interrupted ({ech.printed} messages)", ech.printed > 0
    finally:
        for sub in subs:
            sub.undeclare()
        if look is not None:
            look.undeclare()
        orch.undeclare()
