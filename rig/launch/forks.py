"""Starting a run's nodes from a warmed fork server instead of a fresh interpreter each.

A node's process imports numpy, DART, Pinocchio and Zenoh before it does anything:
0.4-0.7 s of CPU each, three nodes a run, the same three each run of a demo, a sweep or a
test session (and 25-60 s each under the vcan tier's software emulation). The fork server
(``rig.cli.forkserver``) pays that once for the process that runs the orchestrator, and
forks each node from there.

A forked node is what ``subprocess.Popen`` would have started, as far as the rig can
tell: the orchestrator's child (this process is made a child subreaper, and the server
hands each node over by a double fork), in a process group of its own, its output in its
log, the environment it was given, the same command line in /proc, the same exit code.
:class:`ForkedNode` gives the part of ``Popen``'s interface the orchestrator uses.

What a fork cannot give is what the interpreter reads when it starts: the working folder
(``python -m`` puts it first on ``sys.path``) and the ``PYTHON*``, ``LD_*`` and thread-pool
variables. A server is kept per distinct value of those (:func:`start_key`); a node whose
start differs from the running server's gets a new one. ``FORCERIG_FORKSERVER=0`` turns
the server off (every node then starts as its own interpreter, as before).
"""

from __future__ import annotations

import atexit
import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from forcerig.errors import ChildFailedError

#: Set to 0 to start every node as a fresh interpreter.
ENV = "FORCERIG_FORKSERVER"
PR_SET_CHILD_SUBREAPER = 36
#: Environment variables read when an interpreter starts or a native library loads.
START_PREFIXES = ("PYTHON", "LD_", "OPENBLAS", "OMP_", "MKL_", "MALLOC_", "GLIBC_", "RUST_",
                  "ZENOH_", "VIRTUAL_ENV")
#: s for the server to import: minutes under the vcan tier's emulation beside the main suite
#: (more than 120 s once there); a server that dies is seen at once
START_TIMEOUT = 600.0
SERVER = (sys.executable, "-m", "forcerig.rig.cli.forkserver")


def enabled() -> bool:
    """Whether nodes start from a fork server here (``FORCERIG_FORKSERVER`` not 0)."""
    return os.environ.get(ENV, "1") != "0"


def start_key(env: dict[str, str], cwd: str) -> tuple[str, ...]:
    """What a node's interpreter takes from its start: its folder and those variables."""
    return (cwd, *sorted(f"{k}={v}" for k, v in env.items() if k.startswith(START_PREFIXES)))


class ForkedNode:
    """A node forked by the server: ``Popen``'s ``pid``, ``returncode``, ``poll``, ``wait``,
    ``send_signal``, ``terminate`` and ``kill``, on this process's own child."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None
        self._lock = threading.Lock()

    def _reap(self, flags: int) -> int | None:
        with self._lock:
            if self.returncode is None:
                try:
                    pid, status = os.waitpid(self.pid, flags)
                except ChildProcessError:  # reaped elsewhere: its code is lost, say so
                    self.returncode = 255
                    return self.returncode
                if pid == self.pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
            return self.returncode

    def poll(self) -> int | None:
        return self._reap(os.WNOHANG)

    def wait(self, timeout: float | None = None) -> int:
        if timeout is None:
            code = self._reap(0)
            assert code is not None
            return code
        deadline = time.monotonic() + timeout
        while (code := self.poll()) is None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(min(0.005, left))
        return code

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:  # never a PID that was ours and is now another's
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """One server process, for nodes of one :func:`start_key`."""

    def __init__(self, env: dict[str, str], cwd: str) -> None:
        become_subreaper()
        self.proc = subprocess.Popen(
            SERVER, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, cwd=cwd,
            env={**env, "PYTHONUNBUFFERED": "1"}, process_group=0, text=True)
        self._lock = threading.Lock()
        self._ready = False

    def _wait_ready(self) -> None:
        assert self.proc.stdout is not None
        if self._ready:
            return
        box: list[str] = []
        t = threading.Thread(target=lambda: box.append(self.proc.stdout.readline()),  # type: ignore[union-attr]
                             daemon=True)
        t.start()
        deadline = time.monotonic() + START_TIMEOUT
        while t.is_alive() and self.proc.poll() is None and time.monotonic() < deadline:
            t.join(0.5)
        t.join(0.5)  # what it said before it ended, if it ended
        said = box[0].strip() if box else None
        if said != "READY":
            why = (f"ended with exit code {self.proc.returncode}" if self.proc.poll() is not None
                   else f"said {said!r}" if said is not None
                   else f"not ready in {START_TIMEOUT:.0f} s")
            self.close()
            raise ChildFailedError(f"the fork server did not start ({why}; {ENV}=0 starts "
                                   "each node as its own interpreter)")
        self._ready = True

    def spawn(self, argv: list[str], env: dict[str, str], cwd: str, log: Path,
              title: str) -> ForkedNode:
        """Fork ``forcerig ARGV`` with this environment, its output appended to ``log``."""
        with self._lock:
            self._wait_ready()
            assert self.proc.stdin is not None and self.proc.stdout is not None
            req = {"argv": argv, "env": env, "cwd": cwd, "log": str(log), "title": title}
            try:
                self.proc.stdin.write(json.dumps(req) + "\n")
                self.proc.stdin.flush()
                line = self.proc.stdout.readline()
            except OSError as exc:
                raise ChildFailedError(f"the fork server is gone ({exc})") from exc
            try:
                reply = json.loads(line)
                return ForkedNode(int(reply["pid"]), [*SERVER[:1], *argv])
            except (ValueError, KeyError, TypeError) as exc:
                raise ChildFailedError(f"the fork server did not fork {argv[:2]}: said "
                                       f"{line.strip()!r}") from exc

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        """End the server (EOF on its stdin), by its PID if it does not go."""
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


_servers: dict[tuple[str, ...], ForkServer] = {}
_servers_lock = threading.Lock()


def server(env: dict[str, str], cwd: str) -> ForkServer:
    """This process's server for nodes started with ``env`` from ``cwd`` (started now if
    there is none, or it died); one at a time: another start ends the previous one."""
    key = start_key(env, cwd)
    with _servers_lock:
        s = _servers.get(key)
        if s is not None and s.alive():
            return s
        for old in list(_servers.values()):
            old.close()
        _servers.clear()
        s = _servers[key] = ForkServer(env, cwd)
        return s


def warm_up(env: dict[str, str] | None = None, cwd: str | None = None) -> None:
    """Start the server now (it imports while the run sets up its bus), if enabled."""
    if enabled():
        server(dict(os.environ) if env is None else env, cwd or os.getcwd())


def server_pids() -> list[int]:
    """The PIDs of this process's fork servers (which outlive a run, by design)."""
    with _servers_lock:
        return [s.proc.pid for s in _servers.values() if s.alive()]


@atexit.register
def shutdown() -> None:
    """End this process's fork servers."""
    with _servers_lock:
        for s in _servers.values():
            s.close()
        _servers.clear()


def become_subreaper() -> None:
    """Orphans below this process come to it, not to init: the server's nodes, handed
    over (and, for the test session, what its rigs leave behind)."""
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
